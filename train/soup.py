"""The uniform average of checkpoints of one network: ``python -m train soup A.pt B.pt ... --out SOUP.pt``.

A model soup (Wortsman et al., 2022) without training: each floating-point tensor of the state dicts,
batch-norm statistics included, is the mean of the inputs'; integer buffers (the batch norms' step
counters) are the first input's. The inputs must be the same network (architecture, tensor names and
shapes) cut at the same patch geometry; the first input's training config and geometry go into the soup,
so ``export`` and ``train --init`` read it as they read that checkpoint (docs/MODEL.md, "Model soups").
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from cvmrdesc.files import atomic_file, check_output
from train.checkpoint import CheckpointError, file_sha256, load_weights
from train.export import checkpoint_architecture

GEOMETRY = ("support", "max_anisotropy")  # the patch cut a checkpoint was trained on


def _step(ckpt: dict) -> int | None:
    """The training step of a ``best.pt`` (top level) or a ``last.pt`` (its resumable ``state``)."""
    return ckpt.get("step", ckpt.get("state", {}).get("step"))


def _check_same_network(first: dict, other: dict, path: Path, first_path: Path) -> None:
    if checkpoint_architecture(other["config"]) != checkpoint_architecture(first["config"]):
        raise CheckpointError(f"{path}: another architecture than {first_path}'s")
    shapes = {name: tuple(t.shape) for name, t in first["model"].items()}
    if {name: tuple(t.shape) for name, t in other["model"].items()} != shapes:
        raise CheckpointError(f"{path}: other tensors (names or shapes) than {first_path}'s")
    differ = [key for key in GEOMETRY if other.get(key) != first.get(key)]
    if differ:
        raise CheckpointError(f"{path}: another patch geometry than {first_path}'s ({', '.join(differ)})")


def soup(paths: list[Path]) -> dict:
    """The averaged checkpoint of ``paths`` (two or more), recording each input's SHA-256 and step.

    Raises:
        CheckpointError: fewer than two inputs, an input that is no checkpoint (refused unread when it holds
            code), or inputs of different networks or patch geometries; the message names the file.
    """
    if len(paths) < 2:
        raise CheckpointError("a soup needs two checkpoints or more")
    ckpts = [load_weights(path, keys=("model", "config")) for path in paths]
    for path, ckpt in zip(paths[1:], ckpts[1:]):
        _check_same_network(ckpts[0], ckpt, path, paths[0])
    model = {}
    for name, tensor in ckpts[0]["model"].items():
        if tensor.is_floating_point():
            model[name] = torch.stack([ckpt["model"][name].double() for ckpt in ckpts]).mean(0).to(tensor.dtype)
        else:
            model[name] = tensor.clone()
    sources = [
        {"file": path.name, "sha256": file_sha256(path), "step": _step(ckpt)} for path, ckpt in zip(paths, ckpts)
    ]
    steps = [source["step"] for source in sources if source["step"] is not None]
    first = ckpts[0]
    return {
        "model": model,
        "config": first["config"],
        **{key: first[key] for key in (*GEOMETRY, "teacher_sha256") if key in first},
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
