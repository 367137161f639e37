"""Train MRDescNet on PS scenes: ``python -m train.train --scenes DIR [DIR...] --out runs/NAME``.

Scenes come from :mod:`train.scenes.sfm` (multi-view) and :mod:`train.scenes.single_image` (photos).
``--recipe mined`` is Mitra et al.'s (per-epoch distance-stratified matching pairs and bucketed
non-matching ones, :class:`train.sampling.MinedSampler`); ``--recipe hardest`` takes the hardest
non-matching partners inside each batch of random matching pairs. Both use the contrastive loss with
margin 2 and the paper's rotation/zoom perturbation on one side of every pair.

Bounded by ``--minutes`` of training time (cosine learning-rate decay over it); checkpoints atomically
to ``OUT/last.pt`` every ``--checkpoint-minutes`` and resumes from it; validates every epoch (FPR95 on
the test pairs of ``--val-scene``, a multi-view scene kept out of training, and the matching score on
photos held out by the single-image builder) and keeps the checkpoint with the lowest FPR95 in
``OUT/best.pt``. Data-parallel under ``torchrun --nproc_per_node=N`` (gloo on CPU, NCCL on CUDA).
"""

from __future__ import annotations

import argparse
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

from train.checkpoint import load_weights
from train.describe import TorchDescriber, describe_patches
from train.evaluate.homography import match_pair
from train.evaluate.pairs import fpr_at_recall, pair_distances
from train.losses import contrastive_loss, hardest_negatives
from train.model import MRDescNet
from train.sampling import Batch, HardestInBatchSampler, MinedSampler, PatchStore, perturb, perturb_free
from train.scenes.ps import read_ps
from train.scenes.single_image import holdout_split, list_images, load_gray, photometric_noise, random_homography

LOG = logging.getLogger("train")

RECIPES = ("mined", "hardest")
SELECTIONS = ("fpr95", "matching-score")  # the validation figure that picks best.pt
# Validation photos are warped harder than training (wider rotation and scale, strong perspective, tilts
# of planes seen up to 66 degrees off their normal) so that checkpoints are compared where descriptors
# differ, closer to wide-baseline test conditions.
VALIDATION_WARP = {"max_angle": np.pi / 6, "log_scale": 0.7, "anisotropy": 0.3, "perspective": 0.5, "max_tilt": 2.5}


@dataclass
class TrainConfig:
    out: str
    scenes: list[str] = field(default_factory=list)
    val_scene: str | None = None
    val_photos: str | None = None
    recipe: str = "mined"
    select: str = "fpr95"
    minutes: float = 90.0
    bank_channels: tuple[int, int, int] = (16, 32, 32)
    pool_after: tuple[int, int] = (1, 2)
    head_kernels: tuple[int, int] = (1, 3)
    lr: float = 1e-3
    weight_decay: float = 1e-4
    epoch_batches: int = 1000
    pool: int = 30_000
    in_batch_pairs: int = 64
    multiview_share: float = 0.5
    holdout_every: int = 20
    val_pairs: int = 24
    val_test_pairs: int = 20_000
    val_keypoints: int = 500
    checkpoint_minutes: float = 3.0
    log_every: int = 50
    threads: int = 1
    device: str = "auto"
    seed: int = 0
    max_steps: int | None = None
    init: str | None = None
    command: list[str] = field(default_factory=list)


def scene_stats(folder: str | Path, option: str = "--scenes") -> dict:
    """The ``scene.json`` of a PS scene folder, checked to be one (folder, json, the PS files).

    Raises:
        FileNotFoundError: the folder does not exist. NotADirectoryError: it is not a folder.
        ValueError: it is not a PS scene (no or unreadable ``scene.json``, no ``patches.npy``).
    """
    folder = Path(folder)
    if not folder.exists():
        raise FileNotFoundError(f"{option}: scene folder not found: {folder}")
    if not folder.is_dir():
        raise NotADirectoryError(f"{option}: not a scene folder: {folder}")
    files = ("scene.json", "patches.npy", "info.txt", "matches.txt")
    missing = [name for name in files if not (folder / name).is_file()]
    if missing:
        raise ValueError(f"{option}: {folder} is not a PS scene (no {', '.join(missing)}): build it with train.scenes")
    try:
        stats = json.loads((folder / "scene.json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ValueError(f"{option}: {folder / 'scene.json'} cannot be read ({error})") from None
    if not isinstance(stats, dict) or "support" not in stats:
        raise ValueError(f"{option}: {folder / 'scene.json'} is not a scene description (no support)")
    return stats


def scene_geometry(folders: list[str]) -> tuple[float, float]:
    """The ``(support, max_anisotropy)`` every scene was cut at (they must agree: training learns that
    patch geometry; scenes from before affine shape normalisation have none, 1)."""
    built = [scene_stats(f) for f in folders]
    geometries = {(float(b["support"]), float(b.get("max_anisotropy", 1.0))) for b in built}
    if len(geometries) != 1:
        raise ValueError(f"scenes were cut with different (support, max_anisotropy) {sorted(geometries)}: rebuild them")
    return geometries.pop()


def validation_photos(config: TrainConfig) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(source, warped, H) triples of the held-out photos, fixed by the seed, warped by ``VALIDATION_WARP``.

    The hold-out rule and photo size are those the single-image training scene was built with (its
    ``scene.json``), so validation never sees a training photo.
    """
    if not config.val_photos:
        return []
    built = [json.loads((Path(f) / "scene.json").read_text()) for f in config.scenes]
    single = [b for b in built if b.get("kind") == "single-image"]
    every = single[0]["holdout_every"] if single else config.holdout_every
    max_side = single[0]["max_side"] if single else 640
    _, held_out = holdout_split(list_images(config.val_photos), every)
    pairs = []
    for i, path in enumerate(held_out[: config.val_pairs]):
        image = load_gray(path, max_side)
        if image is None:
            continue
        rng = np.random.default_rng([config.seed, 10**6 + i])
        H = random_homography(rng, image.shape[1], image.shape[0], **VALIDATION_WARP)
        warped = photometric_noise(rng, cv2.warpPerspective(image, H, image.shape[::-1]))
        pairs.append((image, warped, H))
    return pairs


def matching_score(
    model: MRDescNet, pairs: list, support: float, num_keypoints: int, device: str, max_anisotropy: float = 1.0
) -> float | None:
    """Mean matching score over validation photo pairs with independently detected SIFT keypoints."""
    if not pairs:
        return None
    describe = TorchDescriber(model, support, device=device, max_anisotropy=max_anisotropy)
    detector = cv2.SIFT_create(num_keypoints)
    scores = []
    for image, warped, H in pairs:
        k1, k2 = detector.detect(image, None), detector.detect(warped, None)
        scores.append(match_pair(k1, describe(image, k1), k2, describe(warped, k2), H).matching_score)
    return float(np.mean(scores))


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
    model: torch.nn.Module, store: PatchStore, batch: Batch, rng: np.random.Generator, recipe: str, device: str
) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """Contrastive loss of one batch; also the matching and non-matching distances (for the sampler)."""
    a_side = np.concatenate([batch.matching[:, 0], batch.non_matching[:, 0]])
    b_side = np.concatenate([batch.matching[:, 1], batch.non_matching[:, 1]])
    anchors, where = np.unique(a_side, return_inverse=True)
    patches = np.concatenate([perturb_free(store.patches(anchors)), perturb(store.patches(b_side), rng)])
    descriptors = model(torch.from_numpy(patches)[:, None].to(device))
    da, db = descriptors[: len(anchors)][torch.from_numpy(where).to(device)], descriptors[len(anchors) :]
    d = (da - db).pow(2).sum(1).add(1e-12).sqrt()
    positive, negative = d[: len(batch.matching)], d[len(batch.matching) :]
    if recipe == "hardest":
        a, b = batch.matching[:, 0], batch.matching[:, 1]
        allowed = store.may_pair(a[:, None], a[None]) & store.may_pair(a[:, None], b[None])
        negative = hardest_negatives(da, db, torch.from_numpy(allowed).to(device))
    loss = contrastive_loss(positive, negative[torch.isfinite(negative)])
    return loss, positive.detach().cpu().numpy(), negative.detach().cpu().numpy()


def _atomic_save(obj: dict, path: Path) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _device(name: str) -> str:
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return name


def build_model(config: TrainConfig) -> MRDescNet:
    return MRDescNet(config.bank_channels, config.pool_after, head_kernels=config.head_kernels)


def check_inputs(config: TrainConfig) -> None:
    """Every input of a run, checked before any training: the options, the scenes (PS scenes, consistent,
    of one patch geometry), the validation photos, ``init`` and a ``last.pt`` to resume from (read
    weights-only, so nothing in them runs; of the scenes' geometry).

    Raises:
        ValueError (CheckpointError for checkpoints), FileNotFoundError, NotADirectoryError: naming the
        option and the file or folder.
    """
    if config.recipe not in RECIPES:
        raise ValueError(f"unknown recipe {config.recipe!r}: one of {RECIPES}")
    if config.select not in SELECTIONS:
        raise ValueError(f"unknown select {config.select!r}: one of {SELECTIONS}")
    if not config.scenes:
        raise ValueError("--scenes: no training scenes given")
    if not 0.0 <= config.multiview_share <= 1.0:
        raise ValueError(f"--multiview-share must be within [0, 1], got {config.multiview_share}")
    for folder in config.scenes:
        scene_stats(folder)
        read_ps(folder)  # consistency: info rows, match and test-pair indices
    if config.val_scene:
        scene_stats(config.val_scene, "--val-scene")
        if read_ps(config.val_scene).test_pairs is None:
            raise ValueError(f"--val-scene: {config.val_scene} has no test_pairs.txt")
    support, max_anisotropy = scene_geometry(config.scenes + ([config.val_scene] if config.val_scene else []))
    if config.val_photos:
        list_images(config.val_photos)  # a clear error for a missing folder
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out: not a folder: {out}")
    if config.init:
        load_weights(config.init, keys=("model",))
    last = out / "last.pt"
    if last.exists():
        ckpt = load_weights(last, keys=("model", "optimizer", "state", "rng"))
        trained = (ckpt.get("support", support), ckpt.get("max_anisotropy", 1.0))
        if trained != (support, max_anisotropy):
            raise ValueError(
                f"{last} was trained on (support, max_anisotropy) {trained}, the scenes give "
                f"{(support, max_anisotropy)}: use the scenes it was trained on, or another --out"
            )


def train(config: TrainConfig) -> dict:
    """Run (or resume) training; returns the final state: step, epoch, history, losses, and the best
    validation (``best_val``: the lowest FPR95, or minus the best matching score when ``select`` is
    ``matching-score`` or there is no validation scene)."""
    check_inputs(config)
    distributed = "WORLD_SIZE" in os.environ and int(os.environ["WORLD_SIZE"]) > 1
    device = _device(config.device)
    if distributed:
        dist.init_process_group("nccl" if device == "cuda" else "gloo")
        rank, world = dist.get_rank(), dist.get_world_size()
        if device == "cuda":
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
            torch.cuda.set_device(device)
    else:
        rank, world = 0, 1
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.threads)
    cv2.setNumThreads(1)
    torch.manual_seed(config.seed)
    support, max_anisotropy = scene_geometry(config.scenes + ([config.val_scene] if config.val_scene else []))
    store = PatchStore(config.scenes, config.multiview_share)
    val_scene = read_ps(config.val_scene) if config.val_scene and rank == 0 else None
    if val_scene is not None:  # a fixed subset keeps validation short
        keep = np.random.default_rng(config.seed).permutation(len(val_scene.test_pairs))[: config.val_test_pairs]
        val_scene.test_pairs = val_scene.test_pairs[np.sort(keep)]
    val_photos = validation_photos(config) if rank == 0 else []
    if rank == 0:
        LOG.info(
            "%d patches, %d matching pairs in %d scenes; support %.1f, max anisotropy %.1f",
            len(store),
            len(store.matches),
            len(config.scenes),
            support,
            max_anisotropy,
        )

    model = build_model(config).to(device)
    if config.init:
        model.load_state_dict(load_weights(config.init, device, keys=("model",))["model"])
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    state = {"step": 0, "epoch": 0, "elapsed": 0.0, "best_val": math.inf, "best_step": -1, "history": [], "loss": []}
    rng = np.random.default_rng([config.seed, rank])
    last = out / "last.pt"
    if last.exists():
        ckpt = load_weights(last, device, keys=("model", "optimizer", "state", "rng"))  # checked by check_inputs
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        state = ckpt["state"]
        rng.bit_generator.state = ckpt["rng"][rank % len(ckpt["rng"])]
        if rank == 0:
            LOG.info(
                "resumed from step %d (%.1f min trained, epoch %d)",
                state["step"],
                state["elapsed"] / 60,
                state["epoch"],
            )
    net = torch.nn.parallel.DistributedDataParallel(model) if distributed else model
    per_rank_batches = max(1, config.epoch_batches // world)
    mined = MinedSampler(store, per_rank_batches, pool=config.pool // world) if config.recipe == "mined" else None
    in_batch = HardestInBatchSampler(store, config.in_batch_pairs) if config.recipe == "hardest" else None

    def gathered_rng() -> list:
        states = [None] * world
        if distributed:
            dist.all_gather_object(states, rng.bit_generator.state)
        else:
            states = [rng.bit_generator.state]
        return states

    def checkpoint() -> None:
        rngs = gathered_rng()
        if rank == 0:
            payload = {
                "model": model.state_dict(),
                "optimizer": optimizer.state_dict(),
                "state": state,
                "support": support,
                "max_anisotropy": max_anisotropy,
            }
            _atomic_save({**payload, "rng": rngs, "config": asdict(config)}, last)

    validated_at = state["history"][-1]["step"] if state["history"] else None  # the same on every rank

    def validate() -> None:
        nonlocal validated_at
        validated_at = state["step"]
        if rank == 0:
            fpr = scene_fpr95(model, val_scene, device)
            score = matching_score(model, val_photos, support, config.val_keypoints, device, max_anisotropy)
            entry = {"step": state["step"], "epoch": state["epoch"], "minutes": state["elapsed"] / 60}
            entry.update({"val_fpr95": fpr, "val_matching_score": score})
            state["history"].append(entry)
            key = fpr if fpr is not None and config.select == "fpr95" else -(score or 0.0)  # lower is better
            if key < state["best_val"]:
                state["best_val"], state["best_step"] = key, state["step"]
                best = {
                    "model": model.state_dict(),
                    "config": asdict(config),
                    "step": state["step"],
                    "support": support,
                    "max_anisotropy": max_anisotropy,
                }
                _atomic_save({**best, **entry}, out / "best.pt")
            with open(out / "log.jsonl", "a") as f:
                f.write(json.dumps(entry) + "\n")
            LOG.info("validation %s", json.dumps(entry))
        if distributed:
            dist.barrier()

    def control(elapsed: float, *flags: bool) -> tuple[float, list[bool]]:
        """Rank 0's clock and decisions, so that every rank follows one learning-rate schedule and stops,
        validates and checkpoints at the same step."""
        tensor = torch.tensor([elapsed, *(float(f) for f in flags)], dtype=torch.float64, device=device)
        if distributed:
            dist.broadcast(tensor, 0)
        values = tensor.tolist()
        return values[0], [bool(v) for v in values[1:]]

    budget = config.minutes * 60
    next_ckpt = state["elapsed"] + config.checkpoint_minutes * 60
    if not state["history"]:
        validate()
    bar = tqdm(desc="train", initial=state["step"], mininterval=30, file=sys.stdout, disable=rank != 0)
    losses: list[float] = []
    batches: list[Batch] = []
    position = state["step"] % per_rank_batches
    while True:
        over = state["elapsed"] >= budget or (config.max_steps is not None and state["step"] >= config.max_steps)
        state["elapsed"], (stop, save) = control(state["elapsed"], over, state["elapsed"] >= next_ckpt)
        if stop:
            break
        if save:
            checkpoint()
            next_ckpt = state["elapsed"] + config.checkpoint_minutes * 60
        tick = time.perf_counter()
        if mined is not None and not batches:
            # a resumed run re-mines its current epoch with the restored network and goes on from its step
            batches = mined.epoch(lambda p: describe_patches(model, p, device=device), rng)[position:]
            position = 0
        batch = batches.pop(0) if mined is not None else in_batch.batch(rng)
        progress = min(state["elapsed"] / budget, 1.0)
        for group in optimizer.param_groups:  # cosine decay over the time budget
            group["lr"] = config.lr * 0.5 * (1 + math.cos(math.pi * progress))
        net.train()
        loss, d_pos, d_neg = batch_loss(net, store, batch, rng, config.recipe, device)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if mined is not None:
            mined.record_mistakes(batch.matching, d_pos, batch.non_matching, d_neg)
        losses.append(loss.item())
        state["step"] += 1
        state["elapsed"] += time.perf_counter() - tick
        bar.update(1)
        if state["step"] % config.log_every == 0:
            state["loss"].append((state["step"], float(np.mean(losses))))
            bar.set_postfix(loss=f"{np.mean(losses):.3f}", lr=f"{optimizer.param_groups[0]['lr']:.2e}")
            losses = []
        if state["step"] % per_rank_batches == 0:
            state["epoch"] += 1
            validate()
    bar.close()
    if validated_at != state["step"]:
        validate()
    checkpoint()
    if distributed:
        dist.destroy_process_group()
    return state


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="run folder: checkpoints and log")
    p.add_argument("--scenes", nargs="+", required=True, help="PS scene folders to train on")
    p.add_argument("--val-scene", help="held-out multi-view PS scene with test pairs (FPR95)")
    p.add_argument("--val-photos", help="the photo folder the single-image scene was built from (held-out photos)")
    p.add_argument("--recipe", choices=RECIPES, default=TrainConfig.recipe)
    p.add_argument("--select", choices=SELECTIONS, default=TrainConfig.select, help="the figure that picks best.pt")
    p.add_argument("--minutes", type=float, default=TrainConfig.minutes, help="training-time budget")
    p.add_argument("--bank-channels", type=int, nargs=3, default=TrainConfig.bank_channels)
    p.add_argument("--pool-after", type=int, nargs=2, default=TrainConfig.pool_after)
    p.add_argument("--head-kernels", type=int, nargs=2, default=TrainConfig.head_kernels)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--epoch-batches", type=int, default=TrainConfig.epoch_batches)
    p.add_argument("--pool", type=int, default=TrainConfig.pool, help="patches re-described per mined epoch")
    p.add_argument(
        "--in-batch-pairs", type=int, default=TrainConfig.in_batch_pairs, help="matching pairs per hardest batch"
    )
    p.add_argument("--multiview-share", type=float, default=TrainConfig.multiview_share)
    p.add_argument("--threads", type=int, default=TrainConfig.threads, help="torch threads per process")
    p.add_argument("--device", default=TrainConfig.device, help="auto (CUDA when present), cpu or cuda")
    p.add_argument("--seed", type=int, default=TrainConfig.seed)
    p.add_argument("--val-pairs", type=int, default=TrainConfig.val_pairs, help="held-out photos to validate on")
    p.add_argument(
        "--val-test-pairs", type=int, default=TrainConfig.val_test_pairs, help="FPR95 pairs (a fixed subset)"
    )
    p.add_argument("--checkpoint-minutes", type=float, default=TrainConfig.checkpoint_minutes)
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--init", help="start from this checkpoint's weights (same architecture)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    config = TrainConfig(
        out=args.out,
        scenes=args.scenes,
        val_scene=args.val_scene,
        val_photos=args.val_photos,
        recipe=args.recipe,
        select=args.select,
        minutes=args.minutes,
        bank_channels=tuple(args.bank_channels),
        pool_after=tuple(args.pool_after),
        head_kernels=tuple(args.head_kernels),
        lr=args.lr,
        epoch_batches=args.epoch_batches,
        pool=args.pool,
        in_batch_pairs=args.in_batch_pairs,
        multiview_share=args.multiview_share,
        threads=args.threads,
        device=args.device,
        seed=args.seed,
        val_pairs=args.val_pairs,
        val_test_pairs=args.val_test_pairs,
        checkpoint_minutes=args.checkpoint_minutes,
        max_steps=args.max_steps,
        init=args.init,
        command=["python", "-m", "train.train", *(argv if argv is not None else sys.argv[1:])],
    )
    try:
        check_inputs(config)
    except (ValueError, OSError) as error:
        p.error(str(error))
    state = train(config)
    print(json.dumps({"step": state["step"], "best_val": state["best_val"], "best_step": state["best_step"]}))


if __name__ == "__main__":
    main()
