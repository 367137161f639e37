"""Train the geometry refiner (:class:`train.refiner_net.RefinerNet`) and export it for the runtime.

``python -m train refiner PHOTOS --out DIR [--minutes 15] [--init CHECKPOINT] [--augment-turn 45]
[--augment-log-size 0.35] [--lr 1e-3] [--width 1] [--pairs-per-warp 100] [--shape-iterations 3] [--threads 2]
[--processes 2] [--seed 7] [--recipe NAME] [--overwrite]``

Data: the training photos of PHOTOS (the validation hold-out, every 20th, left out), each warped twice by
the validation's family of viewpoint changes (:data:`train.training.VALIDATION_WARP`); SIFT detected
independently in the photo and each warp; keypoints paired through the known warp (within 3 px, size
within 2x, any orientation: SIFT's wrong histogram peaks are what the refiner should learn to fix). For a
pair, ``M = L2^-1 J L1`` compares the two patch frames (``L = kp.size * A @ R(omega)``, A the affine shape,
omega the keypoint direction in its normalised frame, J the warp's local Jacobian): it is the identity
when both patches show the same content. Its rotation and log-scale are what the refiner's corrections
of the two keypoints must undo. Each keypoint is cut 4 times, turned by U(-augment_turn, augment_turn)
degrees and scaled by exp(U(-augment_log_size, augment_log_size)) in its normalised frame, so single
keypoints teach covariance too. A comes from ``--shape-iterations`` Baumberg iterations, the count the
exported refiner then reads at inference, which must be its descriptor's.

Loss: ``1 - cos`` of the turn residual and the absolute log-size residual of each pair, plus 0.05 times
a pull of each correction towards undoing the augmentation alone (SIFT's own geometry), which fixes the
free common offset. Adam, cosine learning rate over ``--minutes``. DIR gets ``last.pt`` (weights,
optimizer, step, elapsed minutes and the training options; written atomically every 200 steps and at
the end). A DIR that holds ``last.pt`` is a run to resume, as ``train train`` does: the same options
(and ``--init`` file) only, ``--minutes`` aside, so a longer budget trains on; ``--overwrite`` starts afresh.
At the end of the budget DIR gets ``geometry-refiner.onnx`` (parity-checked against torch). Its
metadata records the training options, the ``--init`` checkpoint's SHA-256, steps and pairs, and with
``--recipe`` the recipe's version, name and stages (:mod:`train.recipes`); without, the version is
``cvmrdesc.__version__ + "+dev"``.
"""

from __future__ import annotations

import argparse
import time
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import torch

import cvmrdesc
from cvmrdesc.files import atomic_file, check_output
from cvmrdesc.patches import (
    SHAPE_ITERATIONS,
    PatchSampler,
    image_angles,
    normalised_angles,
    rotation_matrices,
    to_gray_float,
)
from cvmrdesc.refiner import REFINER_FILE, REFINER_KIND
from cvmrdesc.runtime import check_shape_iterations
from train.checkpoint import CheckpointError, file_sha256, load_weights
from train.data.ps import to_uint8
from train.data.single_image import detect, holdout_split, list_images, load_gray, photometric_noise
from train.export import export_graph
from train.geometry import project, random_homography
from train.recipes import RECIPES, REFINER_RECIPES
from train.refiner_net import REFINER_PATCH, RefinerNet, corrections
from train.training import VALIDATION_WARP

REFINER_SUPPORT = 6.0  # region side in units of kp.size
MAX_ANISOTROPY = 3.0  # 0.5.0's affine shape cap: the refiner reads the descriptor's shapes
# half the predicted turn and three quarters of the predicted log-size, applied at inference: validation 0.5561
# against 0.5532 at full correction (0.5554-0.5558 at the neighbouring 0.4 to 0.6 and 0.6 to 0.9)
TURN_GAIN, SIZE_GAIN = 0.5, 0.75
CUTS = 4  # augmented cuts per keypoint
PAIRS_PER_WARP = 100  # keypoint pairs kept per warp (1.0's and the shipped 1.1's)
WIDTH = 1.0  # factor on RefinerNet's channels (the shipped 1.0's)
ANCHOR_WEIGHT = 0.05
BATCH_PAIRS = 512
HELD_OUT_PAIRS = 2000  # pairs kept out of training for the loss printed every SAVE_EVERY steps
SAVE_EVERY = 200


def keypoint_pairs(source: np.ndarray, warped: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-to-one pairs of (N, 4) ``x y size angle`` keypoints under H: within 3 px and 2x in size, closest
    first, SIFT's repeated keypoints told apart by their angle mapped as a gradient (J^-T).

    Returns:
        index arrays i (source), j (warped) and (P, 2, 2) Jacobians of H at the source points.
    """
    mapped = project(H, source[:, :2].astype(np.float64))
    distance = np.linalg.norm(mapped[:, None] - warped[None, :, :2], axis=2)
    i, j = np.nonzero(distance < 3.0)
    points = source[i, :2].astype(np.float64)
    J = np.stack([(project(H, points + step) - mapped[i]) / 0.5 for step in ([0.5, 0], [0, 0.5])], -1)
    theta = np.deg2rad(source[i, 3])
    gradient = np.linalg.solve(np.transpose(J, (0, 2, 1)), np.stack([np.cos(theta), np.sin(theta)], -1)[..., None])
    turn = (warped[j, 3] - np.degrees(np.arctan2(gradient[:, 1, 0], gradient[:, 0, 0])) + 180.0) % 360.0 - 180.0
    log_size = np.log(warped[j, 2] / (source[i, 2] * np.sqrt(np.abs(np.linalg.det(J)))))
    keep = np.abs(log_size) < np.log(2.0)
    i, j, J, cost = i[keep], j[keep], J[keep], distance[i, j][keep] + 0.01 * np.abs(turn[keep])
    used_i, used_j, picked = set(), set(), []
    for k in np.argsort(cost, kind="stable"):
        if i[k] not in used_i and j[k] not in used_j:
            used_i.add(i[k])
            used_j.add(j[k])
            picked.append(k)
    picked = np.array(picked, np.int64)
    return i[picked], j[picked], J[picked]


def patch_frames(sampler: PatchSampler, geometry: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Affine shapes (N, 2, 2), normalised directions omega (N,) and patch frames ``size * A @ R(omega)``."""
    shapes = sampler.affine_shapes(geometry)
    omega = normalised_angles(np.deg2rad(geometry[:, 3]), shapes)
    return shapes, omega, geometry[:, 2, None, None] * shapes @ rotation_matrices(omega)


def frame_mismatch(frames1: np.ndarray, frames2: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation (radians) and log-scale of ``M = L2^-1 J L1`` per pair, from (P, 2, 2) patch frames and
    Jacobians: both 0 when the two patches show the same content; otherwise what the second keypoint's
    corrections less the first's must be."""
    M = np.linalg.solve(frames2, J @ frames1)
    return np.arctan2(M[:, 1, 0] - M[:, 0, 1], M[:, 0, 0] + M[:, 1, 1]), 0.5 * np.log(np.abs(np.linalg.det(M)))


def augmented_cuts(
    sampler: PatchSampler,
    geometry: np.ndarray,
    shapes: np.ndarray,
    omega: np.ndarray,
    rng,
    turn: float,
    log_size: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, CUTS, P, P) uint8 patches, each turned by (N, CUTS) radians and scaled by exp of (N, CUTS)."""
    turns = np.deg2rad(rng.uniform(-turn, turn, (len(geometry), CUTS)))
    scales = rng.uniform(-log_size, log_size, (len(geometry), CUTS))
    out = np.empty((len(geometry), CUTS, REFINER_PATCH, REFINER_PATCH), np.uint8)
    for k in range(CUTS):
        cut = geometry.copy()
        cut[:, 2] *= np.exp(scales[:, k])
        cut[:, 3] = np.degrees(image_angles(omega + turns[:, k], shapes)) % 360.0
        out[:, k] = to_uint8(sampler(cut, shapes))
    return out, turns, scales


def _photo_pairs(job: tuple) -> dict | None:
    """The pairs of one photo's two warps (:func:`build_pairs`), or None when it gives none."""
    index, path, seed, turn, log_size, pairs_per_warp, shape_iterations = job
    cv2.setNumThreads(1)
    image = load_gray(path, 640)
    if image is None:
        return None
    rng = np.random.default_rng([seed, index])
    detector = cv2.SIFT_create(1000)
    source = detect(detector, image)
    h, w = image.shape
    parts = []
    for _ in range(2):
        H = random_homography(rng, w, h, **VALIDATION_WARP)
        view = cv2.warpPerspective(image, H, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        view = photometric_noise(rng, view)
        valid = cv2.warpPerspective(np.ones_like(image), H, (w, h), flags=cv2.INTER_NEAREST)
        warped = detect(detector, view)
        rows, cols = (np.clip(warped[:, a].round().astype(int), 0, n - 1) for a, n in ((1, h), (0, w)))
        warped = warped[valid[rows, cols] > 0]  # reflected border: no true counterpart
        if len(source) == 0 or len(warped) == 0:
            continue
        i, j, J = keypoint_pairs(source, warped, H)
        if len(i) < 8:
            continue
        pick = rng.choice(len(i), min(pairs_per_warp, len(i)), replace=False)
        part = {}
        frames = []
        for side, img, geometry in (("1", image, source[i[pick]]), ("2", view, warped[j[pick]])):
            sampler = PatchSampler(
                to_gray_float(img),
                REFINER_SUPPORT,
                patch_size=REFINER_PATCH,
                max_anisotropy=MAX_ANISOTROPY,
                shape_iterations=shape_iterations,
            )
            geometry = geometry.astype(np.float64)
            shapes, omega, frame = patch_frames(sampler, geometry)
            frames.append(frame)
            cuts = augmented_cuts(sampler, geometry, shapes, omega, rng, turn, log_size)
            part.update({"patches" + side: cuts[0], "turns" + side: cuts[1], "scales" + side: cuts[2]})
        part["turn"], part["log_size"] = frame_mismatch(frames[0], frames[1], J[pick])
        parts.append(part)
    return {key: np.concatenate([p[key] for p in parts]) for key in parts[0]} if parts else None


def build_pairs(
    photos: str | Path,
    seed: int,
    turn: float,
    log_size: float,
    processes: int,
    pairs_per_warp: int = PAIRS_PER_WARP,
    shape_iterations: int = SHAPE_ITERATIONS,
) -> dict:
    """Every training photo's pairs (module docstring), at most ``pairs_per_warp`` of each warp, as arrays:
    ``patches1/2`` (P, CUTS, 32, 32) uint8, ``turns1/2`` and ``scales1/2`` (P, CUTS) augmentations, ``turn``
    and ``log_size`` (P,) of ``M``.

    Raises:
        RuntimeError: no photo gave a pair.
    """
    training, _ = holdout_split(list_images(photos), 20)
    options = (seed, turn, log_size, pairs_per_warp, shape_iterations)
    jobs = [(index, str(path), *options) for index, path in enumerate(training)]
    # spawned workers: forking a process whose torch thread pool runs can deadlock
    with get_context("spawn").Pool(processes) as pool:
        results = [r for r in pool.imap(_photo_pairs, jobs, chunksize=8) if r is not None]
    if not results:
        raise RuntimeError(f"no photo of {photos} gave a keypoint pair")
    return {key: np.concatenate([r[key] for r in results]) for key in results[0]}


def pair_losses(model: RefinerNet, data: dict, rows: np.ndarray, cuts: tuple[np.ndarray, np.ndarray]) -> tuple:
    """Mean turn loss, log-size loss and anchor of the pairs ``rows``, each side's cut chosen by ``cuts``."""
    patches = [torch.from_numpy(data["patches" + s][rows, c]) for s, c in zip("12", cuts)]
    turn, log_size = corrections(model(torch.cat(patches)[:, None].float() / 255.0))
    n = len(rows)
    applied = [torch.from_numpy(data["turns" + s][rows, c]).float() for s, c in zip("12", cuts)]
    scaled = [torch.from_numpy(data["scales" + s][rows, c]).float() for s, c in zip("12", cuts)]
    target_turn = torch.from_numpy(data["turn"][rows]).float()
    target_size = torch.from_numpy(data["log_size"][rows]).float()
    turn_loss = 1 - torch.cos(turn[n:] + applied[1] - turn[:n] - applied[0] - target_turn)
    size_loss = (log_size[n:] + scaled[1] - log_size[:n] - scaled[0] - target_size).abs()
    anchor = (1 - torch.cos(turn + torch.cat(applied))).mean() + (log_size + torch.cat(scaled)).abs().mean()
    return turn_loss.mean(), size_loss.mean(), anchor


def _save(path: Path, state: dict) -> None:
    with atomic_file(path, overwrite=True) as partial:
        torch.save(state, partial)


def fit(model: RefinerNet, data: dict, out: Path, conf: dict, state: dict | None = None) -> int:
    """Train ``model`` on ``data`` for ``conf["minutes"]`` of wall clock (cosine learning rate from
    ``conf["lr"]``), going on from a ``last.pt`` ``state`` when given; saves ``out/last.pt`` (with ``conf``)
    every ``SAVE_EVERY`` steps and at the end. Returns the step count."""
    minutes, lr, seed = conf["minutes"], conf["lr"], conf["seed"]
    optimizer = torch.optim.Adam(model.parameters(), lr)
    step, elapsed = 0, 0.0
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, elapsed = int(state["step"]), float(state["elapsed"])
    rng = np.random.default_rng([seed, step])
    order = np.random.default_rng(seed).permutation(len(data["turn"]))
    held = min(HELD_OUT_PAIRS, len(order) // 10)  # small data sets (tests) keep most pairs for training
    held_out, training = order[:held], order[held:]
    start = time.time() - elapsed * 60
    while elapsed < minutes:
        for group in optimizer.param_groups:
            group["lr"] = float(lr * 0.5 * (1 + np.cos(np.pi * elapsed / minutes)))  # a plain float: weights-only
        model.train()
        rows = rng.choice(training, BATCH_PAIRS)
        turn_loss, size_loss, anchor = pair_losses(model, data, rows, tuple(rng.integers(0, CUTS, (2, BATCH_PAIRS))))
        optimizer.zero_grad()
        (turn_loss + size_loss + ANCHOR_WEIGHT * anchor).backward()
        optimizer.step()
        step += 1
        elapsed = (time.time() - start) / 60  # one reading for the save and the loop: the last step is saved
        if step % SAVE_EVERY == 0 or elapsed >= minutes:
            model.eval()
            with torch.no_grad():
                first = np.zeros(len(held_out), np.int64)
                held = pair_losses(model, data, held_out, (first, first))
            print(f"step {step}, {elapsed:.1f} min: held-out turn {held[0]:.4f}, log-size {held[1]:.4f}", flush=True)
            saved = {"model": model.state_dict(), "optimizer": optimizer.state_dict(), "step": step, "conf": conf}
            _save(out / "last.pt", {**saved, "pairs": len(data["turn"]), "elapsed": elapsed})
    return step


def export_refiner(model: RefinerNet, path: Path, record: dict, overwrite: bool = False) -> float:
    """Write ``model`` as ONNX with the metadata :class:`cvmrdesc.refiner.GeometryRefiner` reads and how it
    was made (``record``: version, training conf, steps, pairs, recipe), reading affine shapes of the
    Baumberg iterations it was trained on (the conf's); returns the largest output
    difference from torch on random patches, relative to the largest output.

    Raises:
        ValueError: the exported graph disagrees with torch (relative difference above 1e-4).
    """
    metadata = {
        "kind": REFINER_KIND,
        "patch_size": REFINER_PATCH,
        "support": REFINER_SUPPORT,
        "max_anisotropy": MAX_ANISOTROPY,
        "shape_iterations": record["training"]["shape_iterations"],
        "turn_gain": TURN_GAIN,
        "size_gain": SIZE_GAIN,
        **record,
    }
    patches = np.random.default_rng(0).random((16, 1, REFINER_PATCH, REFINER_PATCH), dtype=np.float32)
    with atomic_file(path, overwrite) as partial:
        export_graph(
            model.eval(), partial, metadata, REFINER_PATCH, ("patches", "corrections"), "cvmrdesc geometry refiner"
        )
        session = ort.InferenceSession(str(partial), providers=["CPUExecutionProvider"])
        got = session.run(None, {"patches": patches})[0]
        with torch.no_grad():
            want = model(torch.from_numpy(patches)).numpy()
        difference = float(np.abs(got - want).max() / np.abs(want).max())
        if difference > 1e-4:
            raise ValueError(f"{path}: the exported refiner differs from torch by {difference:.1e} (relative)")
    return difference


def training_conf(args: argparse.Namespace) -> dict:
    """What makes a refiner run: its options (paths as names) and its ``--init`` checkpoint's SHA-256."""
    names = ("minutes", "augment_turn", "augment_log_size", "lr", "width", "pairs_per_warp", "shape_iterations", "seed")
    conf = {name: getattr(args, name) for name in names}
    return {**conf, "photos": Path(args.photos).name, "init_sha256": file_sha256(args.init) if args.init else None}


def recorded_conf(recorded: dict) -> dict:
    """A training conf as read from a checkpoint or model, with the options that 1.0's runs did not record yet
    (``width`` 1, ``pairs_per_warp`` 100, ``shape_iterations`` 3) filled in, so their records still compare equal."""
    return {"width": WIDTH, "pairs_per_warp": PAIRS_PER_WARP, "shape_iterations": SHAPE_ITERATIONS, **recorded}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("photos", help="folder of training photographs (every 20th is held out for validation)")
    p.add_argument("--out", required=True, help="run folder: last.pt and geometry-refiner.onnx")
    p.add_argument("--minutes", type=float, default=15.0, help="training wall clock (default: %(default)s)")
    p.add_argument("--init", help="start from this run's last.pt weights (a checkpoint of this command)")
    p.add_argument("--augment-turn", type=float, default=45.0, help="cut turns, degrees (default: %(default)s)")
    p.add_argument("--augment-log-size", type=float, default=0.35, help="cut log-scales (default: %(default)s)")
    p.add_argument("--lr", type=float, default=1e-3, help="Adam's peak learning rate (default: %(default)s)")
    p.add_argument("--width", type=float, default=WIDTH, help="factor on the network's channels (default: %(default)s)")
    p.add_argument(
        "--pairs-per-warp", type=int, default=PAIRS_PER_WARP, help="pairs kept per warped photo (default: %(default)s)"
    )
    p.add_argument("--threads", type=int, default=2, help="torch threads (default: %(default)s)")
    p.add_argument("--processes", type=int, default=2, help="data-building processes (default: %(default)s)")
    p.add_argument("--recipe", choices=REFINER_RECIPES, help="the recipe this run is the last stage of (metadata)")


def _resumed_state(out: Path, conf: dict, p: argparse.ArgumentParser) -> dict:
    """``out/last.pt``, refused when it records another training conf than ``conf`` (``minutes`` aside)."""
    state = load_weights(out / "last.pt", keys=("model", "optimizer", "step", "elapsed", "conf"))
    recorded = recorded_conf(state["conf"])
    differ = sorted(key for key in conf if key != "minutes" and recorded.get(key) != conf[key])
    if differ:
        p.error(
            f"--out {out} holds a run trained with other {', '.join(differ)} ({recorded}): "
            "give its options to resume it, or --overwrite to train afresh"
        )
    if state["elapsed"] >= conf["minutes"] and (out / REFINER_FILE).is_file():
        p.error(f"--out {out}: trained for {state['elapsed']:.1f} minutes and exported; a longer --minutes goes on")
    return state


def _initial_weights(model: RefinerNet, path: str, width: float, p: argparse.ArgumentParser) -> None:
    """Load ``--init``'s weights into ``model`` (of ``--width`` ``width``), naming the file when they are not a
    refiner's of that width."""
    try:
        state = load_weights(path, keys=("model",))
    except CheckpointError as error:
        p.error(f"--init: {error}")
    conf = state.get("conf")
    trained = recorded_conf(conf)["width"] if isinstance(conf, dict) else width
    if trained != width:
        p.error(f"--init {path}: a refiner of --width {trained}, this run's is {width}")
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as error:  # another network's state dict
        p.error(f"--init {path}: not a geometry refiner checkpoint ({str(error).splitlines()[0]})")


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    photos, out = Path(args.photos), Path(args.out)
    if not photos.is_dir():
        p.error(f"photos: {photos} is not a folder")
    for name in ("minutes", "lr", "augment_turn", "augment_log_size", "width", "pairs_per_warp"):
        if not 0 < getattr(args, name) < float("inf"):
            p.error(f"--{name.replace('_', '-')} must be > 0 and finite, got {getattr(args, name)}")
    if args.threads < 1 or args.processes < 1:
        p.error("--threads and --processes must be >= 1")
    try:
        check_shape_iterations(args.shape_iterations, "--shape-iterations")
    except ValueError as error:
        p.error(str(error))
    resuming = (out / "last.pt").is_file() and not args.overwrite
    check_output(out, inputs=[photos], overwrite=args.overwrite or resuming)  # a run's own folder resumes
    model = RefinerNet(args.width)
    if args.init:
        _initial_weights(model, args.init, args.width, p)
    conf = training_conf(args)
    state = _resumed_state(out, conf, p) if resuming else None
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    out.mkdir(parents=True, exist_ok=True)
    if state is not None and state["elapsed"] >= args.minutes:  # trained out: export only
        model.load_state_dict(state["model"])
        steps, pairs = int(state["step"]), state.get("pairs")
    else:
        augment = (args.augment_turn, args.augment_log_size)
        data = build_pairs(photos, args.seed, *augment, args.processes, args.pairs_per_warp, args.shape_iterations)
        pairs = len(data["turn"])
        print(f"{pairs} keypoint pairs from {photos}", flush=True)
        steps = fit(model, data, out, conf, state)
    recipe = RECIPES[args.recipe] if args.recipe else None
    record = {
        "version": recipe.version if recipe else cvmrdesc.__version__ + "+dev",
        "training": conf,
        "training_steps": steps,
        "training_pairs": pairs,
        "recipe": recipe.name if recipe else None,
        "stages": recipe.commands() if recipe else None,
    }
    # the run's own product: a resumed run with a longer budget replaces it, as train train its best.pt
    difference = export_refiner(model, out / REFINER_FILE, record, overwrite=True)
    print(f"wrote {out / REFINER_FILE} (parity with torch {difference:.1e})")
