"""A trainable checkpoint from an exported model: ``python -m train import-onnx MODEL --out FILE.pt``.

The export folds each batch norm into the convolution before it, so an ONNX file holds, per
convolution, only the folded weights W' and bias b'. To fine-tune such a model (``train --init
FILE.pt``) the batch norms are rebuilt around W': their running mean and variance become the
per-channel mean m and variance v of ``W' * x`` over real patches, their scale sqrt(v + eps) and their
shift m + b'. In evaluation mode that is exactly the ONNX function (checked against onnxruntime before
anything is written); in training mode, where a batch's own statistics replace m and v, nearly so.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper

from cvmrdesc.files import atomic_file, check_output
from cvmrdesc.runtime import DescriptorSession
from train.checkpoint import file_sha256
from train.export import calibration_patches
from train.losses import DEFAULT_LOSS
from train.model import MRDescNet, from_architecture

PARITY = 1e-4  # largest relative difference to onnxruntime accepted


def folded_layers(model: onnx.ModelProto) -> list[tuple[np.ndarray, np.ndarray]]:
    """(weight, bias) of every Conv and Gemm node, in graph order (the bank's, the head's, the fc)."""
    initializers = {i.name: numpy_helper.to_array(i).copy() for i in model.graph.initializer}
    return [
        (initializers[node.input[1]], initializers[node.input[2]])
        for node in model.graph.node
        if node.op_type in ("Conv", "Gemm")
    ]


def network_from_onnx(path: str | Path, patches: np.ndarray) -> MRDescNet:
    """The network of an exported model with its batch norms rebuilt from ``patches`` ((N, 96, 96) float32).

    Raises:
        ValueError: the file's layers do not fit its architecture, or the rebuilt network differs from
            onnxruntime's output by more than :data:`PARITY`.
    """
    session = DescriptorSession(path, num_threads=1)
    net = from_architecture(session.info.metadata["architecture"]).eval()
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    norms = [m for m in net.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    layers = folded_layers(onnx.load(str(path)))
    if len(layers) != len(convs) + 1 or any(w.shape != tuple(c.weight.shape) for (w, _), c in zip(layers, convs)):
        raise ValueError(f"{path}: its Conv/Gemm layers do not fit the architecture in its metadata")
    with torch.no_grad():
        for (weight, _), conv, norm in zip(layers, convs, norms):
            conv.weight.copy_(torch.from_numpy(weight))
            norm.reset_running_stats()  # mean 0, variance 1: the norm passes W' * x through, near enough
            norm.running_var.fill_(1.0 - norm.eps)  # exactly: (z - 0) / sqrt(1 - eps + eps)
            norm.weight.fill_(1.0)
            norm.bias.zero_()
        net.fc.weight.copy_(torch.from_numpy(layers[-1][0]))
        net.fc.bias.copy_(torch.from_numpy(layers[-1][1]))
        _calibrate(net, convs, norms, [b for _, b in layers[:-1]], torch.from_numpy(patches[:, None]))
    _check_parity(net, session, patches, path)
    return net


def _calibrate(net: MRDescNet, convs: list, norms: list, biases: list[np.ndarray], patches: torch.Tensor) -> None:
    """Set each batch norm from the statistics of its convolution's output, all in one pass: with the norms
    passing z through plus b', every layer already sees the inputs of the ONNX function."""
    outputs: dict[int, list[torch.Tensor]] = {i: [] for i in range(len(convs))}
    hooks = [c.register_forward_hook(lambda _, __, z, i=i: outputs[i].append(z)) for i, c in enumerate(convs)]
    for norm, bias in zip(norms, biases):
        norm.bias.copy_(torch.from_numpy(bias))
    for start in range(0, len(patches), 256):
        net(patches[start : start + 256])
    for hook in hooks:
        hook.remove()
    for i, (norm, bias) in enumerate(zip(norms, biases)):
        z = torch.cat(outputs[i]).transpose(0, 1).flatten(1).double()
        mean, var = z.mean(1), z.var(1, unbiased=False)
        norm.running_mean.copy_(mean)
        norm.running_var.copy_(var)
        norm.weight.copy_(torch.sqrt(var + norm.eps))
        norm.bias.copy_(mean + torch.from_numpy(bias).double())


def _check_parity(net: MRDescNet, session: DescriptorSession, patches: np.ndarray, path: str | Path) -> None:
    with torch.no_grad():
        ours = net(torch.from_numpy(patches[:256, None])).numpy()
    theirs = session.run_batched(patches[:256], 64)
    error = float(np.abs(ours - theirs).max() / np.abs(theirs).max())
    if error > PARITY:
        raise ValueError(f"{path}: the rebuilt network differs from onnxruntime's by {error:.1e} (relative)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", type=Path, help="exported ONNX model (fp32), e.g. cvmrdesc/models/mrdesc.onnx")
    p.add_argument("--out", type=Path, required=True, help="checkpoint to write (for train --init)")
    p.add_argument("--calibration", type=Path, help="PS scene whose patches set the batch norms (default: a photo)")


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    if not args.model.is_file():
        p.error(f"model not found: {args.model}")
    try:
        check_output(args.out, [args.model], args.overwrite)
    except OSError as error:
        p.error(f"--out: {error}")
    info = DescriptorSession(args.model, num_threads=1).info
    patches = calibration_patches(args.calibration, info.support, info.max_anisotropy, count=2048)
    net = network_from_onnx(args.model, patches)
    config = {
        "architecture": net.architecture(),
        "shape_iterations": info.shape_iterations,  # an inference setting, kept by a re-export
        "loss": info.metadata.get("loss", DEFAULT_LOSS),  # what a fine-tune and a re-export carry on with
    }
    with atomic_file(args.out, args.overwrite) as partial:
        source = f"{args.model.name} {info.version}"
        # the patch geometry where a trained checkpoint has it, so a re-export and a resumed run read it there
        geometry = {"support": info.support, "max_anisotropy": info.max_anisotropy}
        # what the recipe runner checks a finished import-onnx stage by (train.__main__.stage_complete)
        calibration = str(args.calibration.resolve()) if args.calibration else None
        made_from = {"source_sha256": file_sha256(args.model), "calibration": calibration}
        torch.save({"model": net.state_dict(), "config": config, **geometry, "source": source, **made_from}, partial)
    print(f"wrote {args.out}: MRDesc {info.version} with rebuilt batch norms, {len(patches)} calibration patches")
