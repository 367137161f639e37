"""The uniform average of checkpoints of one network: ``python -m train soup A.pt B.pt ... --out SOUP.pt``.

A model soup (Wortsman et al., 2022) without training: each floating-point tensor of the state dicts,
batch-norm statistics included, is the mean of the inputs'; integer buffers (the batch norms' step
counters) are the first input's. The inputs must be the same network (architecture, tensor names and
shapes) trained on the same patch geometry (support, anisotropy cap, shape iterations); the first input's
training config and geometry go into the soup, so ``export`` and ``train --init`` read it as they read that
checkpoint (docs/MODEL.md, "Model soups").
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from cvmrdesc.files import atomic_file, check_output
from train.checkpoint import CheckpointError, file_sha256, load_weights
from train.export import checkpoint_architecture, training_geometry


def _step(ckpt: dict) -> int | None:
    """The training step of a ``best.pt`` (top level) or a ``last.pt`` (its resumable ``state``)."""
    return ckpt.get("step", ckpt.get("state", {}).get("step"))


def _network(ckpt: dict) -> dict[str, dict]:
    """What two checkpoints must share to be averaged, by the name an error gives it."""
    return {
        "architecture": checkpoint_architecture(ckpt["config"]),
        "set of tensors (names, shapes)": {name: tuple(tensor.shape) for name, tensor in ckpt["model"].items()},
        "patch geometry (support, anisotropy cap, shape iterations)": training_geometry(ckpt),
    }


def _load(path: Path) -> tuple[dict, str, dict[str, dict]]:
    """A checkpoint, its SHA-256 (unchanged while it was read: a running training may replace a last.pt) and
    what it must share with the others."""
    sha256 = file_sha256(path) if path.is_file() else None
    ckpt = load_weights(path, keys=("model", "config"))
    if file_sha256(path) != sha256:
        raise CheckpointError(f"{path}: changed while it was read (a training still writing it?)")
    try:
        return ckpt, sha256, _network(ckpt)
    except (CheckpointError, AttributeError, TypeError, KeyError) as error:
        raise CheckpointError(f"{path}: not a checkpoint of this kind ({error})") from None


def soup(paths: list[Path]) -> dict:
    """The averaged checkpoint of ``paths`` (two or more), recording each input's SHA-256 and step.

    Raises:
        CheckpointError: fewer than two inputs, an input that is no checkpoint (refused unread when it holds
            code), or inputs of different networks or patch geometries; the message names the file.
    """
    if len(paths) < 2:
        raise CheckpointError("a soup needs two checkpoints or more")
    loaded = [_load(path) for path in paths]
    first_network = loaded[0][2]
    for path, (_, _, network) in zip(paths[1:], loaded[1:]):
        differ = [name for name, shared in first_network.items() if network[name] != shared]
        if differ:
            raise CheckpointError(f"{path}: another {' and '.join(differ)} than {paths[0]}'s")
    ckpts = [ckpt for ckpt, _, _ in loaded]
    model = {}
    for name, tensor in ckpts[0]["model"].items():
        if tensor.is_floating_point():
            model[name] = torch.stack([ckpt["model"][name].double() for ckpt in ckpts]).mean(0).to(tensor.dtype)
        else:
            model[name] = tensor.clone()
    sources = [
        {"file": path.name, "sha256": sha256, "step": _step(ckpt)} for path, (ckpt, sha256, _) in zip(paths, loaded)
    ]
    steps = [source["step"] for source in sources if source["step"] is not None]
    first = ckpts[0]
    return {
        "model": model,
        "config": first["config"],
        **{key: first[key] for key in ("support", "max_anisotropy", "teacher_sha256") if key in first},
        "step": max(steps) if steps else None,  # the training the soup has seen; no validation of its own
        "soup": sources,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoints", type=Path, nargs="+", help="checkpoints to average (best.pt, last.pt, ...)")
    p.add_argument("--out", type=Path, required=True, help="the averaged checkpoint to write (for export)")


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    try:
        check_output(args.out, args.checkpoints, args.overwrite)
    except OSError as error:
        p.error(f"--out: {error}")
    try:
        averaged = soup(args.checkpoints)
    except CheckpointError as error:
        p.error(str(error))
    with atomic_file(args.out, args.overwrite) as partial:
        torch.save(averaged, partial)
    steps = ", ".join(str(source["step"]) for source in averaged["soup"])
    print(f"wrote {args.out}: the mean of {len(args.checkpoints)} checkpoints (steps {steps})")
