"""Train MRDescNet on PS scenes: ``python -m train train --scenes DIR [DIR...] --out runs/NAME``.

Scenes come from ``python -m train scene sfm`` (multi-view) and ``scene photos`` (single-image).
``--sampling hardest`` (the default, the shipped models') takes the hardest non-matching partners inside
each batch of random matching pairs; ``--sampling mined`` is Mitra et al.'s (per-epoch distance-stratified
matching pairs and bucketed non-matching ones, :class:`train.sampling.MinedSampler`). Both use the
contrastive loss with margin 2 (``--loss triplet --unit-length``: HardNet's triplet margin loss on the
hardest partners, with unit-length descriptors) and the paper's rotation/zoom perturbation on one side of
every pair. ``--init-partial`` starts a changed architecture from the tensors of ``--init`` that fit it.
``--teacher MODEL.onnx`` adds ``--distill-weight`` times the squared distance to that exported model's
descriptors of the same patches (:mod:`train.teacher`), to train a leaner network from a larger one.

Bounded by ``--minutes`` of training time (cosine learning-rate decay over it) and ``--max-steps``;
checkpoints atomically to ``OUT/last.pt`` every ``--checkpoint-minutes`` and after every validation, and
resumes from it (only with the settings it was started with; the run-control options ``RUN_CONTROL`` may
change); validates every epoch (FPR95 on the test pairs of ``--val-scene``, a multi-view scene kept out of
training, and the matching score on photos held out by the single-image builder) and keeps the checkpoint
with the best ``--select`` figure in ``OUT/best.pt`` (the lowest FPR95, or the highest matching score with
``--select matching-score`` or without a validation scene); writes ``OUT/result.json`` (what the run
reached, and its config) when the budget is spent or ``--max-steps`` is reached (the run is complete),
and removes it when a run starts or resumes. A non-empty ``OUT`` without ``last.pt`` is refused unless
``--overwrite``; ``OUT`` never is or holds an input. Data-parallel under ``torchrun --nproc_per_node=N
-m train train ...`` (gloo on CPU, NCCL on CUDA).

The options are :class:`TrainConfig`'s fields, generated from it (:mod:`train.cli`).
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from cvmrdesc.cpu import has_bf16
from cvmrdesc.files import OutputExistsError, atomic_file, check_output
from cvmrdesc.patches import SHAPE_ITERATIONS
from cvmrdesc.runtime import check_shape_iterations
from train.checkpoint import file_sha256, load_weights
from train.cli import add_dataclass_arguments, dataclass_from_arguments
from train.data.ps import PSScene, SceneInfo, read_ps
from train.data.single_image import holdout_split, list_images, load_gray, photometric_noise
from train.describe import TorchDescriber, describe_patches
from train.geometry import random_homography
from train.losses import (
    DEFAULT_LOSS,
    HYBRID_ALPHA,
    MARGINS,
    TRIPLET_LOSSES,
    contrastive_loss,
    distillation_loss,
    hardest_negatives,
    second_order_regulariser,
    triplet_margin_loss,
)
from train.metrics import fpr_at_recall, match_warped_pairs, pair_distances
from train.model import Architecture, MRDescNet
from train.sampling import (
    SAMPLINGS,
    Batch,
    HardestInBatchSampler,
    MinedSampler,
    PatchStore,
    cut_of,
    perturb,
    perturb_free,
)
from train.teacher import Teacher

LOG = logging.getLogger("train")

SELECTIONS = ("fpr95", "matching-score")  # the validation figure that picks best.pt
LOSSES = tuple(MARGINS)
# Validation photos are warped harder than training (wider rotation and scale, strong perspective, tilts
# of planes seen up to 66 degrees off their normal) so that checkpoints are compared where descriptors
# differ, closer to wide-baseline test conditions.
VALIDATION_WARP = {"max_angle": np.pi / 6, "log_scale": 0.7, "anisotropy": 0.3, "perspective": 0.5, "max_tilt": 2.5}
CHECKPOINT_KEYS = ("model", "optimizer", "state", "rng")


def _option(help: str, **metadata) -> dict:
    return {"metadata": {"help": help, **metadata}}


@dataclass
class TrainConfig:
    """Every setting of a training run; ``python -m train train`` has one option per field."""

    out: str = field(**_option("run folder: checkpoints, log and result"))
    scenes: list[str] = field(**_option("PS scene folders to train on"))
    val_scene: str | None = field(default=None, **_option("held-out multi-view PS scene with test pairs (FPR95)"))
    val_photos: str | None = field(
        default=None, **_option("the photo folder the single-image scene was built from (held-out photos)")
    )
    sampling: str = field(default="hardest", **_option("batch composition", choices=tuple(SAMPLINGS)))
    select: str = field(default="fpr95", **_option("the validation figure that picks best.pt", choices=SELECTIONS))
    loss: str = field(
        default=DEFAULT_LOSS,
        **_option(
            "contrastive (margin 2), triplet (HardNet's, margin 1) or hybrid (HyNet's triplet on its hybrid "
            "similarity, margin 1.2); the triplet losses need --unit-length",
            choices=LOSSES,
        ),
    )
    sos_weight: float = field(
        default=0.0, **_option("weight of SOSNet's second-order regularisation beside the triplet loss (0 = off)")
    )
    hybrid_alpha: float = field(
        default=HYBRID_ALPHA,
        **_option("--loss hybrid's weight of the squared distance, t(d) = d + alpha d^2 / 2 (HyNet's 2)"),
    )
    minutes: float = field(default=90.0, **_option("training-time budget (validation not counted)"))
    architecture: Architecture = field(default_factory=Architecture)
    lr: float = field(default=1e-3, **_option("peak learning rate (cosine decay over the budget)"))
    weight_decay: float = field(default=1e-4, **_option("Adam weight decay"))
    epoch_batches: int = field(default=1000, **_option("batches per epoch (validation after each)"))
    pool: int = field(default=30_000, **_option("patches re-described per mined epoch"))
    in_batch_pairs: int = field(default=64, **_option("matching pairs per hardest batch"))
    multiview_share: float = field(default=0.5, **_option("share of matching pairs from multi-view scenes"))
    other_cuts: list[str] = field(
        default_factory=list,
        **_option(
            "the same keypoints as --scenes cut another way (train recut): each training patch is read from a cut "
            "drawn at random"
        ),
    )
    holdout_every: int = field(default=20, **_option("photo hold-out rule when no single-image scene says it"))
    max_side: int = field(default=640, **_option("validation photo size when no single-image scene says it"))
    val_pairs: int = field(default=24, **_option("held-out photos to validate on"))
    val_test_pairs: int = field(default=20_000, **_option("FPR95 pairs (a fixed subset)"))
    val_keypoints: int = field(default=500, **_option("SIFT keypoints per validation view"))
    checkpoint_minutes: float = field(default=3.0, **_option("training minutes between checkpoints"))
    log_every: int = field(default=50, **_option("steps per logged mean loss"))
    threads: int = field(default=1, **_option("torch threads per process"))
    device: str = field(default="auto", **_option("auto (CUDA when present), cpu or cuda"))
    bf16: bool = field(
        default=False,
        **_option(
            "the network's forward under bfloat16 autocast (weights, gradients and losses stay float32), for CPUs "
            "with AVX-512 BF16 or AMX and for GPUs: 1.65-2.3x faster steps on a 2-core AVX-512 BF16 EPYC"
        ),
    )
    seed: int = field(default=0, **_option("fixes initialisation, batches and validation subsets"))
    max_steps: int | None = field(default=None, **_option("stop after this many steps (default: the budget only)"))
    init: str | None = field(
        default=None, **_option("start from this checkpoint's weights (same architecture, unless --init-partial)")
    )
    init_partial: bool = field(
        default=False, **_option("with --init: take the tensors that fit a changed architecture, the rest afresh")
    )
    shape_iterations: int = field(
        default=SHAPE_ITERATIONS,
        **_option("Baumberg iterations the scenes' affine shapes were estimated with (validation cuts the same)"),
    )
    teacher: str | None = field(
        default=None, **_option("an fp32 cvmrdesc ONNX model whose descriptors the network also learns (distillation)")
    )
    distill_weight: float = field(
        default=1.0, **_option("with --teacher: weight of the squared distance to the teacher's descriptors")
    )


def scene_info(folder: str | Path, option: str = "--scenes") -> SceneInfo:
    """The ``scene.json`` of a PS scene folder, checked to be one (folder, json, the PS files).

    Raises:
        FileNotFoundError: the folder does not exist. NotADirectoryError: it is not a folder.
        ValueError: it is not a PS scene (no or unreadable ``scene.json``, no ``patches.npy``).
        Each message starts with ``option``.
    """
    folder = Path(folder)
    files = ("scene.json", "patches.npy", "info.txt", "matches.txt")
    missing = [name for name in files if not (folder / name).is_file()] if folder.is_dir() else []
    if missing:
        raise ValueError(f"{option}: {folder} is not a PS scene (no {', '.join(missing)}): build it with train scene")
    try:
        return SceneInfo.read(folder)
    except (OSError, ValueError) as error:
        raise type(error)(f"{option}: {error}") from None


def scene_geometry(folders: list[str], shape_iterations: int = SHAPE_ITERATIONS) -> tuple[float, float]:
    """The ``(support, max_anisotropy)`` every scene was cut at (they must agree: training learns that
    patch geometry; scenes from before affine shape normalisation have none, 1). Scenes cut at another
    count of shape iterations than ``shape_iterations`` are refused: validation and export cut theirs so."""
    infos = {f: scene_info(f) for f in folders}
    for folder, info in infos.items():
        cut_at = info.stats.get("shape_iterations", SHAPE_ITERATIONS)
        if cut_at != shape_iterations:
            raise ValueError(
                f"{folder} was cut at {cut_at} shape iterations; this run validates and exports at "
                f"{shape_iterations} (--shape-iterations)"
            )
    geometries = {info.geometry for info in infos.values()}
    if len(geometries) != 1:
        raise ValueError(f"scenes were cut with different (support, max_anisotropy) {sorted(geometries)}: rebuild them")
    return geometries.pop()


def check_other_cuts(folders: list[str], scenes: list[PSScene], support: float) -> None:
    """Each of ``folders`` is a PS scene of the training scenes' ``support`` holding one of ``scenes``'
    keypoints (:func:`train.sampling.cut_of`); its affine shapes may be cut any way.

    Raises:
        ValueError: naming ``--other-cuts`` and the folder.
    """
    for folder in folders:
        info = scene_info(folder, "--other-cuts")
        if info.support != support:
            raise ValueError(f"--other-cuts: {folder} was cut at support {info.support}, the scenes at {support}")
        try:
            cut_of(scenes, read_ps(folder), folder)
        except ValueError as error:
            raise ValueError(f"--other-cuts: {error}") from None


def held_out_warps(
    photos: str | Path, every: int, max_side: int, count: int, seed: int
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(source, warped, H) triples of the first ``count`` photos held out by ``every`` (at most ``max_side``
    pixels), each warped once by ``VALIDATION_WARP`` with photometric noise, fixed by ``seed``."""
    _, held_out = holdout_split(list_images(photos), every)
    pairs = []
    for i, path in enumerate(held_out[:count]):
        image = load_gray(path, max_side)
        if image is None:
            continue
        rng = np.random.default_rng([seed, 10**6 + i])
        H = random_homography(rng, image.shape[1], image.shape[0], **VALIDATION_WARP)
        warped = photometric_noise(rng, cv2.warpPerspective(image, H, image.shape[::-1]))
        pairs.append((image, warped, H))
    return pairs


def validation_photos(config: TrainConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """:func:`held_out_warps` of the held-out photos, with the hold-out rule and photo size the
    single-image training scene was built with (its ``scene.json``), so validation never sees a training
    photo."""
    if not config.val_photos:
        return []
    single = [info for info in map(SceneInfo.read, config.scenes) if info.kind == "single-image"]
    every = single[0].holdout_every if single else config.holdout_every
    max_side = single[0].max_side if single else config.max_side
    return held_out_warps(config.val_photos, every, max_side, config.val_pairs, config.seed)


def matching_score(
    model: MRDescNet,
    pairs: list,
    support: float,
    num_keypoints: int,
    device: str,
    max_anisotropy: float = 1.0,
    shape_iterations: int = SHAPE_ITERATIONS,
) -> float | None:
    """Mean matching score over validation photo pairs with independently detected SIFT keypoints."""
    if not pairs:
        return None
    describe = TorchDescriber(
        model, support, device=device, max_anisotropy=max_anisotropy, shape_iterations=shape_iterations
    )
    return float(np.mean([r.matching_score for r in match_warped_pairs(pairs, describe, num_keypoints)]))


def scene_fpr95(model: MRDescNet, scene, device: str) -> float | None:
    """FPR at 95% recall on a PS scene's test pairs."""
    if scene is None:
        return None
    used = np.unique(scene.test_pairs[:, :2])
    position = np.full(len(scene.patches), -1, np.int64)
    position[used] = np.arange(len(used))
    descriptors = describe_patches(model, perturb_free(scene.patches[used]), device=device)
    distances = pair_distances(descriptors, position[scene.test_pairs[:, :2]])
    return fpr_at_recall(distances, scene.test_pairs[:, 2] == 1)


def batch_loss(
    model: torch.nn.Module,
    store: PatchStore,
    batch: Batch,
    rng: np.random.Generator,
    sampling: str,
    device: str,
    loss: str = DEFAULT_LOSS,
    sos_weight: float = 0.0,
    teacher: Teacher | None = None,
    distill_weight: float = 1.0,
    bf16: bool = False,
    hybrid_alpha: float = HYBRID_ALPHA,
) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """The ``loss`` of one batch (plus ``sos_weight`` times the second-order term, with the triplet loss,
    and ``distill_weight`` times the squared distance to the ``teacher``'s descriptors of the same patches, perturbed
    ones included); also the (P,) matching and (Q,) non-matching distances (for the sampler). ``bf16`` runs the
    model's forward under bfloat16 autocast; its descriptors are float32 again before any distance. ``hybrid_alpha`` is
    the hybrid loss's ``alpha``."""
    a_side = np.concatenate([batch.matching[:, 0], batch.non_matching[:, 0]])
    b_side = np.concatenate([batch.matching[:, 1], batch.non_matching[:, 1]])
    anchors, where = np.unique(a_side, return_inverse=True)
    patches = np.concatenate([perturb_free(store.patches(anchors, rng)), perturb(store.patches(b_side, rng), rng)])
    with torch.autocast(torch.device(device).type, torch.bfloat16, enabled=bf16):
        descriptors = model(torch.from_numpy(patches)[:, None].to(device)).float()
    da, db = descriptors[: len(anchors)][torch.from_numpy(where).to(device)], descriptors[len(anchors) :]
    d = (da - db).pow(2).sum(1).add(1e-12).sqrt()
    positive, negative = d[: len(batch.matching)], d[len(batch.matching) :]
    if sampling == "hardest":
        a, b = batch.matching[:, 0], batch.matching[:, 1]
        allowed = torch.from_numpy(store.may_pair(a[:, None], a[None]) & store.may_pair(a[:, None], b[None])).to(device)
        negative = hardest_negatives(da, db, allowed)
    if loss in TRIPLET_LOSSES:
        if sampling != "hardest":
            raise ValueError(f"the {loss} loss needs the hardest in-batch partners (sampling 'hardest')")
        alpha = hybrid_alpha if loss == "hybrid" else 0.0
        value = triplet_margin_loss(positive, negative, MARGINS[loss], alpha)
        if sos_weight:
            value = value + sos_weight * second_order_regulariser(da, db, allowed)
    else:
        value = contrastive_loss(positive, negative[torch.isfinite(negative)])
    if teacher is not None:
        value = value + distill_weight * distillation_loss(descriptors, teacher.describe(patches, device))
    return value, positive.detach().cpu().numpy(), negative.detach().cpu().numpy()


def _atomic_save(obj: dict, path: Path) -> None:
    with atomic_file(path, overwrite=True) as partial:
        torch.save(obj, partial)


def _device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


def _all_scenes(config: TrainConfig) -> list[str]:
    return config.scenes + ([config.val_scene] if config.val_scene else [])


def check_options(config: TrainConfig) -> None:
    """The options that need no file: known sampling and selection, scenes given, a share within [0, 1]."""
    if config.sampling not in SAMPLINGS:
        raise ValueError(f"unknown sampling {config.sampling!r}: one of {tuple(SAMPLINGS)}")
    if config.select not in SELECTIONS:
        raise ValueError(f"unknown select {config.select!r}: one of {SELECTIONS}")
    if not config.scenes:
        raise ValueError("--scenes: no training scenes given")
    if not 0.0 <= config.multiview_share <= 1.0:
        raise ValueError(f"--multiview-share must be within [0, 1], got {config.multiview_share}")
    if config.loss not in LOSSES:
        raise ValueError(f"unknown loss {config.loss!r}: one of {LOSSES}")
    triplet = config.loss in TRIPLET_LOSSES
    if triplet != config.architecture.unit_length:  # margin 2 is out of reach of unit vectors
        needed = "--unit-length" if triplet else "--no-unit-length"
        raise ValueError(f"--loss {config.loss} needs {needed}")
    if triplet and config.sampling != "hardest":
        raise ValueError(f"--loss {config.loss} needs --sampling hardest (its negatives are the hardest in the batch)")
    check_shape_iterations(config.shape_iterations, "--shape-iterations")
    if config.init_partial and not config.init:
        raise ValueError("--init-partial needs --init")
    if not (math.isfinite(config.sos_weight) and config.sos_weight >= 0):
        raise ValueError(f"--sos-weight must be finite and >= 0, got {config.sos_weight}")
    if config.sos_weight and not triplet:
        raise ValueError("--sos-weight needs a triplet loss (SOSNet's term regularises its unit-length descriptors)")
    if not (math.isfinite(config.hybrid_alpha) and config.hybrid_alpha >= 0):
        raise ValueError(f"--hybrid-alpha must be finite and >= 0, got {config.hybrid_alpha}")
    if config.hybrid_alpha != TrainConfig.hybrid_alpha and config.loss != "hybrid":
        raise ValueError("--hybrid-alpha needs --loss hybrid (the weight of its squared distance)")
    if not (math.isfinite(config.distill_weight) and config.distill_weight > 0):
        raise ValueError(f"--distill-weight must be finite and > 0, got {config.distill_weight}")
    if config.distill_weight != TrainConfig.distill_weight and not config.teacher:
        raise ValueError("--distill-weight needs --teacher (the weight of the distance to its descriptors)")


# what a resumed run may change: where it runs and how long, never what or how it trains
RUN_CONTROL = ("out", "minutes", "max_steps", "checkpoint_minutes", "threads", "device", "log_every")
_PATHS = ("scenes", "val_scene", "val_photos", "init", "teacher", "other_cuts")


def _comparable(config: dict, ignore: tuple[str, ...] = RUN_CONTROL) -> dict:
    """A config as plain JSON data (tuples as lists), paths resolved, the ``ignore`` fields left out."""
    defaults = asdict(TrainConfig(out="", scenes=[]))
    merged = {**defaults, **config}  # fields newer than a checkpoint: their defaults
    merged["architecture"] = {**defaults["architecture"], **(config.get("architecture") or {})}
    plain = json.loads(json.dumps(merged))
    for key in _PATHS:
        value = plain.get(key)
        if value is not None:
            resolved = [str(Path(v).resolve()) for v in (value if isinstance(value, list) else [value])]
            plain[key] = resolved if isinstance(value, list) else resolved[0]
    return {key: value for key, value in plain.items() if key not in ignore}


def differing_fields(recorded: dict, config: TrainConfig, ignore: tuple[str, ...] = RUN_CONTROL) -> dict:
    """The fields of ``config`` whose values differ from the ``recorded`` config (a checkpoint's or
    ``result.json``'s), but for ``ignore``: ``{field: (recorded, now)}``, paths compared resolved."""
    before, now = _comparable(recorded, ignore), _comparable(asdict(config), ignore)
    return {key: (before.get(key), value) for key, value in now.items() if before.get(key) != value}


def _check_weights(weights: dict, architecture: Architecture, path: Path, option: str) -> None:
    """``weights`` (a state dict) fit ``architecture``; else a ValueError naming ``path``."""
    try:
        MRDescNet(architecture).load_state_dict(weights)
    except (RuntimeError, TypeError, AttributeError) as error:
        first = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise ValueError(
            f"{option}: {path}: its weights do not fit the architecture {architecture.to_dict()} ({first})"
        ) from None


def fitting_weights(weights: dict, model: torch.nn.Module) -> tuple[dict, list[str]]:
    """The tensors of ``weights`` that fit ``model`` by name and shape, and the names of the model's others.
    A batch norm behind a convolution that starts afresh starts afresh too: its statistics were another's."""
    own = model.state_dict()
    fit = {k: v for k, v in weights.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    fresh_conv = False
    for name, module in model.named_modules():  # definition order: each batch norm follows its conv
        if isinstance(module, torch.nn.Conv2d):
            fresh_conv = f"{name}.weight" not in fit
        elif isinstance(module, torch.nn.BatchNorm2d) and fresh_conv:
            for key in [k for k in fit if k.startswith(f"{name}.")]:
                del fit[key]
    return fit, [k for k in own if k not in fit]


def _check_init(config: TrainConfig) -> None:
    weights = load_weights(config.init, keys=("model",))["model"]
    if not config.init_partial:
        _check_weights(weights, config.architecture, Path(config.init), "--init")
    elif not any(v.ndim for v in fitting_weights(weights, MRDescNet(config.architecture))[0].values()):
        raise ValueError(f"--init: {config.init}: no tensor fits the architecture {config.architecture.to_dict()}")


def check_resumable(last: Path, geometry: tuple[float, float], config: TrainConfig | None = None) -> None:
    """``last`` (when it exists) is a checkpoint, read weights-only, trained on the scenes' patch geometry
    and, given ``config``, with the same settings but for :data:`RUN_CONTROL` and of its architecture.

    Raises:
        ValueError (CheckpointError for unreadable checkpoints): naming ``last`` (and the differing fields).
    """
    if not last.exists():
        return
    ckpt = load_weights(last, keys=CHECKPOINT_KEYS)
    trained = (ckpt.get("support", geometry[0]), ckpt.get("max_anisotropy", 1.0))
    if trained != geometry:
        raise ValueError(
            f"{last} was trained on (support, max_anisotropy) {trained}, the scenes give "
            f"{geometry}: use the scenes it was trained on, or another --out"
        )
    if config is None:
        return
    if isinstance(ckpt.get("config"), dict):
        differ = differing_fields(ckpt["config"], config)
        if differ:
            details = "; ".join(f"{key}: {there!r} there, {now!r} now" for key, (there, now) in differ.items())
            raise ValueError(
                f"{last}: this run was started with other settings ({', '.join(differ)}), and resuming it would "
                f"mix two runs ({details}): give its settings again (only {', '.join(RUN_CONTROL)} may change), "
                "or another --out"
            )
    _check_weights(ckpt["model"], config.architecture, last, "--out")
    if config.teacher and ckpt.get("teacher_sha256") not in (None, file_sha256(config.teacher)):
        raise ValueError(
            f"{last} was trained with another teacher than the file {config.teacher} is now (its SHA-256 differs): "
            "resuming would mix two teachers; give that file back, or another --out"
        )


def check_output_folder(config: TrainConfig, overwrite: bool = False) -> None:
    """``out`` is a folder to write in: not, and not inside, an input (so ``--init`` and ``--teacher`` are
    not in it), and empty, a run to resume (it holds ``last.pt``), or ``overwrite`` is given.

    Raises:
        OutputExistsError (an OSError), NotADirectoryError: naming ``--out``.
    """
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out: not a folder: {out}")
    inputs = [*config.scenes, config.val_scene, config.val_photos, config.init, config.teacher]
    try:
        check_output(out, [item for item in inputs if item], overwrite=True)
    except OutputExistsError as error:
        raise OutputExistsError(f"--out: {error}") from None
    if out.is_dir() and any(out.iterdir()) and not (out / "last.pt").exists() and not overwrite:
        raise OutputExistsError(
            f"--out: {out} is not empty and holds no last.pt to resume from: pass --overwrite to train into it "
            "(its best.pt, log.jsonl and result.json are replaced), or choose another --out"
        )


def check_inputs(config: TrainConfig, overwrite: bool = False) -> None:
    """Every input of a run, checked before any training: the options, the scenes (PS scenes, consistent,
    of one patch geometry), the teacher (:class:`train.teacher.Teacher`), the validation photos, the output
    folder (:func:`check_output_folder`), ``init`` and a ``last.pt`` to resume from (read weights-only, so
    nothing in them runs; weights of the configured architecture; ``last.pt`` of the scenes' geometry,
    trained with the same settings and teacher).

    Raises:
        ValueError (CheckpointError for checkpoints), FileNotFoundError, NotADirectoryError: naming the
        option and the file or folder.
    """
    check_options(config)
    for folder in config.scenes:
        scene_info(folder)
    if config.val_scene:
        scene_info(config.val_scene, "--val-scene")
    geometry = scene_geometry(_all_scenes(config), config.shape_iterations)
    if config.teacher:  # before the scenes are read in full
        Teacher(config.teacher, geometry, config.architecture)
    scenes = [read_ps(folder) for folder in config.scenes]  # consistency: info rows, match and test-pair indices
    check_other_cuts(config.other_cuts, scenes, geometry[0])
    if config.val_scene and read_ps(config.val_scene).test_pairs is None:
        raise ValueError(f"--val-scene: {config.val_scene} has no test_pairs.txt")
    if config.val_photos:
        list_images(config.val_photos)  # a clear error for a missing folder
    check_output_folder(config, overwrite)
    if config.init:
        _check_init(config)
    check_resumable(Path(config.out) / "last.pt", geometry, config)


@dataclass
class Run:
    """The state of one training process: what it trains, on what, and where it stands.

    ``state`` is what checkpoints carry: step, epoch, elapsed (training seconds), best_val, best_step,
    history (validation entries) and loss (``(step, mean loss)`` pairs).
    """

    config: TrainConfig
    device: str
    rank: int
    world: int
    out: Path
    support: float
    max_anisotropy: float
    store: PatchStore
    model: MRDescNet
    optimizer: torch.optim.Optimizer
    rng: np.random.Generator
    state: dict
    val_scene: PSScene | None = None
    val_photos: list = field(default_factory=list)
    teacher: Teacher | None = None
    net: torch.nn.Module | None = None
    mined: MinedSampler | None = None
    in_batch: HardestInBatchSampler | None = None
    per_rank_batches: int = 1
    batches: list[Batch] = field(default_factory=list)  # the rest of the current mined epoch
    position: int = 0  # where a resumed run re-enters its mined epoch
    validated_at: int | None = None

    @property
    def distributed(self) -> bool:
        return self.world > 1


def set_up_process(config: TrainConfig) -> tuple[str, int, int]:
    """Device, rank and world size: joins the process group under torchrun; threads and the torch seed."""
    device = _device(config.device)
    rank, world = 0, 1
    if "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1:
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
        rank, world = dist.get_rank(), dist.get_world_size()
        if device == "cuda":
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
            torch.cuda.set_device(device)
    torch.set_num_threads(config.threads)
    cv2.setNumThreads(1)
    torch.manual_seed(config.seed)
    if config.bf16 and device == "cpu" and not has_bf16():
        LOG.warning("--bf16 on a CPU without AVX-512 BF16 or AMX: without those instructions it may run slower")
    return device, rank, world


def validation_scene(config: TrainConfig) -> PSScene | None:
    """The validation scene with a fixed subset of ``val_test_pairs`` test pairs (keeps validation short)."""
    if not config.val_scene:
        return None
    scene = read_ps(config.val_scene)
    keep = np.random.default_rng(config.seed).permutation(len(scene.test_pairs))[: config.val_test_pairs]
    scene.test_pairs = scene.test_pairs[np.sort(keep)]
    return scene


def set_up(config: TrainConfig) -> Run:
    """Everything a run needs before its first step: process group, data, network, optimizer, samplers."""
    device, rank, world = set_up_process(config)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    if rank == 0:
        (out / "result.json").unlink(missing_ok=True)  # the run is complete again only when it ends
        if not (out / "last.pt").exists():  # a fresh run (into an --overwrite folder): no earlier run's files
            for name in ("best.pt", "log.jsonl"):
                (out / name).unlink(missing_ok=True)
    support, max_anisotropy = scene_geometry(_all_scenes(config), config.shape_iterations)
    store = PatchStore(config.scenes, config.multiview_share, config.other_cuts)
    val_scene = validation_scene(config) if rank == 0 else None
    val_photos = validation_photos(config) if rank == 0 else []
    if rank == 0:
        LOG.info(
            "%d patches, %d matching pairs in %d scenes; support %.1f, max anisotropy %.1f",
            *(len(store), len(store.matches), len(config.scenes), support, max_anisotropy),
        )
    model = MRDescNet(config.architecture).to(device)
    if config.init:
        weights, fresh = fitting_weights(load_weights(config.init, device, keys=("model",))["model"], model)
        model.load_state_dict(weights, strict=not config.init_partial)
        if fresh and rank == 0:
            LOG.info("--init-partial: %s start afresh", ", ".join(fresh))
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    state = {"step": 0, "epoch": 0, "elapsed": 0.0, "best_val": math.inf, "best_step": -1, "history": [], "loss": []}
    rng = np.random.default_rng([config.seed, rank])
    run = Run(config, device, rank, world, out, support, max_anisotropy, store, model, optimizer, rng, state)
    run.val_scene, run.val_photos = val_scene, val_photos
    if config.teacher:
        run.teacher = Teacher(config.teacher, (support, max_anisotropy), config.architecture, config.threads)
    return run


def resume(run: Run) -> None:
    """Continue from ``OUT/last.pt`` when it exists (checked by :func:`check_inputs`): weights, optimizer,
    state and this rank's random generator."""
    last = run.out / "last.pt"
    if not last.exists():
        return
    ckpt = load_weights(last, run.device, keys=CHECKPOINT_KEYS)
    run.model.load_state_dict(ckpt["model"])
    run.optimizer.load_state_dict(ckpt["optimizer"])
    run.state = ckpt["state"]
    run.rng.bit_generator.state = ckpt["rng"][run.rank % len(ckpt["rng"])]
    if run.rank == 0:
        minutes, epoch = run.state["elapsed"] / 60, run.state["epoch"]
        LOG.info("resumed from step %d (%.1f min trained, epoch %d)", run.state["step"], minutes, epoch)


def set_up_sampling(run: Run) -> None:
    """The data-parallel wrapper and the batch sampler; where the current epoch stands."""
    config = run.config
    run.net = torch.nn.parallel.DistributedDataParallel(run.model) if run.distributed else run.model
    run.per_rank_batches = max(1, config.epoch_batches // run.world)
    if config.sampling == "mined":
        run.mined = MinedSampler(run.store, run.per_rank_batches, pool=config.pool // run.world)
    else:
        run.in_batch = HardestInBatchSampler(run.store, config.in_batch_pairs)
    run.position = run.state["step"] % run.per_rank_batches
    run.validated_at = run.state["history"][-1]["step"] if run.state["history"] else None  # the same on every rank


def _gathered_rng(run: Run) -> list:
    if not run.distributed:
        return [run.rng.bit_generator.state]
    states = [None] * run.world
    dist.all_gather_object(states, run.rng.bit_generator.state)
    return states


def save_checkpoint(run: Run) -> None:
    """Write ``OUT/last.pt`` atomically: weights, optimizer, state and every rank's random generator."""
    rngs = _gathered_rng(run)
    if run.rank == 0:
        payload = {
            "model": run.model.state_dict(),
            "optimizer": run.optimizer.state_dict(),
            "state": run.state,
            "support": run.support,
            "max_anisotropy": run.max_anisotropy,
            "teacher_sha256": run.teacher.sha256 if run.teacher else None,
        }
        _atomic_save({**payload, "rng": rngs, "config": asdict(run.config)}, run.out / "last.pt")


def _save_best(run: Run, entry: dict) -> None:
    best = {
        "model": run.model.state_dict(),
        "config": asdict(run.config),
        "step": run.state["step"],
        "support": run.support,
        "max_anisotropy": run.max_anisotropy,
        "teacher_sha256": run.teacher.sha256 if run.teacher else None,
    }
    _atomic_save({**best, **entry}, run.out / "best.pt")


def validate(run: Run) -> None:
    """Rank 0 measures FPR95 and the matching score, logs them and keeps ``best.pt``; all ranks wait for it.
    ``last.pt`` is saved right after, so that a crash never leaves ``best.pt`` and ``log.jsonl`` ahead of
    the checkpoint a resumed run starts from."""
    state, config = run.state, run.config
    run.validated_at = state["step"]
    if run.rank == 0:
        fpr = scene_fpr95(run.model, run.val_scene, run.device)
        score = matching_score(
            run.model,
            run.val_photos,
            run.support,
            config.val_keypoints,
            run.device,
            run.max_anisotropy,
            config.shape_iterations,
        )
        entry = {"step": state["step"], "epoch": state["epoch"], "minutes": state["elapsed"] / 60}
        entry.update({"val_fpr95": fpr, "val_matching_score": score})
        state["history"].append(entry)
        key = fpr if fpr is not None and config.select == "fpr95" else -(score or 0.0)  # lower is better
        if key < state["best_val"]:
            state["best_val"], state["best_step"] = key, state["step"]
            _save_best(run, entry)
        with open(run.out / "log.jsonl", "a") as f:
            f.write(json.dumps(entry) + "\n")
        LOG.info("validation %s", json.dumps(entry))
    if run.distributed:
        dist.barrier()
    save_checkpoint(run)


def control(run: Run, elapsed: float, *flags: bool) -> tuple[float, list[bool]]:
    """Rank 0's clock and decisions, so that every rank follows one learning-rate schedule and stops,
    validates and checkpoints at the same step."""
    tensor = torch.tensor([elapsed, *(float(f) for f in flags)], dtype=torch.float64, device=run.device)
    if run.distributed:
        dist.broadcast(tensor, 0)
    values = tensor.tolist()
    return values[0], [bool(v) for v in values[1:]]


def next_batch(run: Run) -> Batch:
    """The next batch: of the current mined epoch (mined afresh with the current network when spent; a
    resumed run re-mines its epoch and goes on from its step), or a new hardest-in-batch one."""
    if run.mined is None:
        return run.in_batch.batch(run.rng)
    if not run.batches:
        describe = functools.partial(describe_patches, run.model, device=run.device)
        run.batches = run.mined.epoch(describe, run.rng)[run.position :]
        run.position = 0
    return run.batches.pop(0)


def step(run: Run, batch: Batch) -> float:
    """One optimizer step on ``batch`` at the cosine learning rate of the elapsed budget; the loss."""
    config = run.config
    progress = min(run.state["elapsed"] / (config.minutes * 60), 1.0)
    for group in run.optimizer.param_groups:  # cosine decay over the time budget
        group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * progress))
    run.net.train()
    loss, d_pos, d_neg = batch_loss(
        run.net,
        run.store,
        batch,
        run.rng,
        config.sampling,
        run.device,
        config.loss,
        config.sos_weight,
        run.teacher,
        config.distill_weight,
        config.bf16,
        hybrid_alpha=config.hybrid_alpha,
    )
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    run.optimizer.step()
    if run.mined is not None:
        run.mined.record_mistakes(batch.matching, d_pos, batch.non_matching, d_neg)
    return loss.item()


def _log_loss(run: Run, losses: list[float], bar: tqdm) -> list[float]:
    """Every ``log_every`` steps: the mean loss into the state and the progress bar; the losses still to log."""
    if run.state["step"] % run.config.log_every:
        return losses
    run.state["loss"].append((run.state["step"], float(np.mean(losses))))
    bar.set_postfix(loss=f"{np.mean(losses):.3f}", lr=f"{run.optimizer.param_groups[0]['lr']:.2e}")
    return []


def write_result(run: Run) -> None:
    """``OUT/result.json`` (rank 0): the run is complete; what it reached and its config (a recipe compares it)."""
    if run.rank == 0:
        result = {k: run.state[k] for k in ("step", "epoch", "elapsed", "best_val", "best_step")}
        result["config"] = asdict(run.config)
        with atomic_file(run.out / "result.json", overwrite=True) as partial:
            partial.write_text(json.dumps(result))


def train(config: TrainConfig, overwrite: bool = False) -> dict:
    """Run (or resume) training; returns the final state: step, epoch, history, losses, and the best
    validation (``best_val``: the lowest FPR95, or minus the best matching score when ``select`` is
    ``matching-score`` or there is no validation scene). ``overwrite``: train into a non-empty ``out``
    that holds no ``last.pt`` (:func:`check_output_folder`)."""
    check_inputs(config, overwrite)
    run = set_up(config)
    resume(run)
    set_up_sampling(run)
    state, budget = run.state, config.minutes * 60
    next_ckpt = state["elapsed"] + config.checkpoint_minutes * 60
    if not state["history"]:
        validate(run)
    bar = tqdm(desc="train", initial=state["step"], mininterval=30, file=sys.stdout, disable=run.rank != 0)
    losses: list[float] = []
    while True:
        over = state["elapsed"] >= budget or (config.max_steps is not None and state["step"] >= config.max_steps)
        state["elapsed"], (stop, save) = control(run, state["elapsed"], over, state["elapsed"] >= next_ckpt)
        if stop:
            break
        if save:
            save_checkpoint(run)
            next_ckpt = state["elapsed"] + config.checkpoint_minutes * 60
        tick = time.perf_counter()
        losses.append(step(run, next_batch(run)))
        state["step"] += 1
        state["elapsed"] += time.perf_counter() - tick
        bar.update(1)
        losses = _log_loss(run, losses, bar)
        if state["step"] % run.per_rank_batches == 0:
            state["epoch"] += 1
            validate(run)
    bar.close()
    if run.validated_at != state["step"]:
        validate(run)
    save_checkpoint(run)
    write_result(run)
    if run.distributed:
        dist.destroy_process_group()
    return state


def add_arguments(p: argparse.ArgumentParser) -> None:
    """One option per :class:`TrainConfig` field."""
    add_dataclass_arguments(p, TrainConfig)


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Train as ``args`` say; bad inputs are argparse errors before any training."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    try:
        config = dataclass_from_arguments(TrainConfig, args)
        check_inputs(config, args.overwrite)
    except (ValueError, OSError) as error:
        p.error(str(error))
    state = train(config, args.overwrite)
    print(json.dumps({"step": state["step"], "best_val": state["best_val"], "best_step": state["best_step"]}))
