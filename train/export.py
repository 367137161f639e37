"""Export a trained MRDescNet to ONNX for the runtime, with its metadata, and check parity.

``python -m train export --checkpoint runs/NAME/best.pt --out models/mrdesc.onnx [--calibration SCENE]
[--recipe NAME] [--overwrite]`` writes the fp32 model and, beside it, ``mrdesc-fp16.onnx`` (fp16 weights and
arithmetic behind float32 input and output, for GPUs) and ``mrdesc-int8.onnx`` (static QDQ
quantization, per-channel int8 weights and uint8 activations, calibrated on real patches). All three
are written under temporary names and moved into place only after every parity check passed.

The metadata's version is the recipe's with ``--recipe`` (:mod:`train.recipes`), whose name and stages it
then records too (the checkpoint must have been trained as the recipe's last training stage trains: its
scenes, validation scene and sampling), and ``cvmrdesc.__version__ + "+dev"`` without, so that a model of
another run never passes for a shipped one.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import tempfile
import warnings
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process
from torch import nn

import cvmrdesc
from cvmrdesc.cpu import int8_saturates
from cvmrdesc.files import atomic_file, check_output
from cvmrdesc.patches import PATCH_SIZE, SHAPE_ITERATIONS, PatchSampler, keypoint_geometry, to_gray_float
from cvmrdesc.runtime import META_PREFIX, MODEL_SUFFIXES, check_shape_iterations, unfused_int8
from train.checkpoint import CheckpointError, file_sha256, load_weights
from train.data.ps import read_ps
from train.losses import DEFAULT_LOSS, HYBRID_ALPHA, MARGINS
from train.model import DESCRIPTOR_SIZE, MRDescNet, from_architecture
from train.recipes import RECIPES, Recipe
from train.sampling import SAMPLINGS
from train.training import TrainConfig

# checkpoints written before the architecture was one entry of the config held its fields flat; those of
# 0.1.0 held bank_channels alone, and the loader of the time defaulted the others to 0.1.0's network
_FLAT_ARCHITECTURE = ("bank_channels", "pool_after", "head_kernels")
_FLAT_DEFAULTS = {"pool_after": [2, 3], "head_kernels": [3, 3]}


def checkpoint_architecture(config: dict) -> dict:
    """The architecture a checkpoint's config records (``config["architecture"]``, or the flat fields of
    checkpoints from before it; 0.1.0's record ``bank_channels`` alone: pooling after conv 2 and 3 and a
    3x3 first head convolution, as their loader assumed).

    Raises:
        CheckpointError: the config records none.
    """
    if "architecture" in config:
        return config["architecture"]
    if "bank_channels" in config:
        return {key: config.get(key, _FLAT_DEFAULTS.get(key)) for key in _FLAT_ARCHITECTURE}
    raise CheckpointError("the checkpoint's config records no architecture")


def training_geometry(ckpt: dict) -> dict:
    """The patch cut a checkpoint was trained on: ``support`` (None where unrecorded), ``max_anisotropy`` and
    ``shape_iterations``, read at the top level where a trained checkpoint keeps them, else in its config
    (imports by older code), else at the defaults of checkpoints from before them."""
    config = ckpt["config"]
    return {
        "support": ckpt.get("support", config.get("support")),
        "max_anisotropy": ckpt.get("max_anisotropy", config.get("max_anisotropy", 1.0)),
        "shape_iterations": config.get("shape_iterations", SHAPE_ITERATIONS),
    }


def load_checkpoint(path: str | Path) -> tuple[MRDescNet, dict]:
    """Model (eval mode) and the checkpoint's dictionary (config, step, validation score).

    Raises:
        CheckpointError: the file is missing, unsafe (read weights-only: nothing in it is run) or not a
            training checkpoint; the message names it.
        RuntimeError: the weights do not fit the recorded architecture.
    """
    ckpt = load_weights(path, keys=("model", "config"))
    try:
        model = from_architecture(checkpoint_architecture(ckpt["config"]))
    except (CheckpointError, ValueError) as error:
        raise CheckpointError(f"{path}: {error}") from None
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt


def real_patches(support: float, count: int = 256, max_anisotropy: float = 1.0) -> np.ndarray:
    """(count, 96, 96) float32 patches at SIFT keypoints of a scikit-image photograph."""
    from skimage import data

    gray = cv2.cvtColor(data.astronaut(), cv2.COLOR_RGB2GRAY)
    keypoints = cv2.SIFT_create(count).detect(gray, None)[:count]
    return PatchSampler(to_gray_float(gray), support, max_anisotropy=max_anisotropy)(keypoint_geometry(keypoints))


def parity(model: MRDescNet, onnx_path: str | Path, patches: np.ndarray, fused_int8: bool = False) -> float:
    """Largest |onnxruntime - torch| over the descriptors of ``patches``, relative to their largest magnitude.

    An int8 model runs unfused (:func:`cvmrdesc.runtime.unfused_int8`) unless ``fused_int8``, so the figure is
    the same on every CPU, whether or not its fused int8 kernels saturate."""
    options = ort.SessionOptions() if fused_int8 else unfused_int8(ort.SessionOptions())
    session = ort.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"])
    got = session.run(None, {session.get_inputs()[0].name: patches[:, None]})[0]
    with torch.no_grad():
        want = model(torch.from_numpy(patches[:, None])).numpy()
    return float(np.abs(got - want).max() / np.abs(want).max())


class _Half(nn.Module):
    """float32 in, float32 out, fp16 inside: the runtime feeds every model the same arrays."""

    def __init__(self, model: MRDescNet):
        super().__init__()
        self.model = copy.deepcopy(model).half()

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        return self.model(patches.half()).float()


def export_graph(
    model: nn.Module, out: str | Path, metadata: dict, patch_size: int, names: tuple[str, str], doc: str
) -> None:
    """Write ``model`` as ONNX: input ``names[0]`` (n, 1, patch_size, patch_size) float32, output ``names[1]``
    (n, ...), a dynamic batch, and its ``cvmrdesc.*`` metadata (checked by onnx)."""
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    example = torch.zeros(2, 1, patch_size, patch_size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about the shape check, which holds at export
        torch.onnx.export(
            model,
            (example,),
            str(out),
            input_names=[names[0]],
            output_names=[names[1]],
            dynamic_axes={names[0]: {0: "n"}, names[1]: {0: "n"}},
            opset_version=17,
            dynamo=False,
        )
    _write_metadata(out, metadata, doc)


def export(model: MRDescNet, out: str | Path, metadata: dict, half: bool = False) -> None:
    """Write ``model`` as ONNX (input ``patches`` N x 1 x 96 x 96 float32, output ``descriptors`` N x 128
    float32), fp16 inside when ``half``."""
    graph = _Half(model.eval()) if half else model.eval()
    export_graph(graph, out, metadata, PATCH_SIZE, ("patches", "descriptors"), _DESCRIPTOR_DOC)


_DESCRIPTOR_DOC = "cvmrdesc multi-resolution descriptor (Mitra et al.)"


def _write_metadata(path: Path, metadata: dict, doc: str = _DESCRIPTOR_DOC) -> None:
    """Replace the ``cvmrdesc.*`` metadata of an ONNX file (values JSON-encoded) and check the model."""
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = META_PREFIX + key, json.dumps(value)
    proto.doc_string = doc
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


class _Calibration(CalibrationDataReader):
    def __init__(self, patches: np.ndarray, batch: int = 64):
        self.batches = iter([{"patches": patches[i : i + batch, None]} for i in range(0, len(patches), batch)])

    def get_next(self) -> dict | None:
        return next(self.batches, None)


def quantize_int8(fp32_path: str | Path, out: str | Path, calibration: np.ndarray, metadata: dict) -> None:
    """Static QDQ int8 model of an exported fp32 one: Conv and Gemm with per-channel int8 weights and
    uint8 activations, ranges calibrated (min-max) on ``calibration`` (K, 96, 96) float32 patches; the view
    resampling and normalisation stay float32."""
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        # symbolic shape inference cannot follow the view MatMuls; ONNX's own inference suffices here
        quant_pre_process(str(fp32_path), str(prepared), skip_symbolic_shape=True)
        quantize_static(
            str(prepared),
            str(out),
            _Calibration(calibration),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            op_types_to_quantize=["Conv", "Gemm", "MaxPool", "Relu"],
        )
    _write_metadata(Path(out), metadata)


def calibration_patches(
    scene: str | Path | None, support: float, max_anisotropy: float, count: int = 1024, seed: int = 0
) -> np.ndarray:
    """(count, 96, 96) float32 patches: random ones of a PS scene, or :func:`real_patches` when None."""
    if scene is None:
        return real_patches(support, count, max_anisotropy)
    patches = read_ps(scene).patches
    pick = np.sort(np.random.default_rng(seed).choice(len(patches), min(count, len(patches)), replace=False))
    return patches[pick].astype(np.float32) / 255


def model_metadata(
    ckpt: dict,
    model: MRDescNet,
    support: float | None = None,
    recipe: Recipe | None = None,
    shape_iterations: int | None = None,
) -> dict:
    """What the runtime and the model card need; ``support`` overrides the training one (the support the
    scenes were cut at) and ``shape_iterations`` the training patches' Baumberg iterations (or those of the
    model a checkpoint was imported from), each when chosen by measurement on validation data. Scene names
    only, no paths.

    Raises:
        TypeError, ValueError: ``shape_iterations`` is no count from 1 to 10.
    """
    config, trained = ckpt["config"], training_geometry(ckpt)
    sampling = config.get("sampling", config.get("recipe", ""))  # "recipe" in checkpoints from before
    loss = config.get("loss", DEFAULT_LOSS)
    return {
        "version": recipe.version if recipe else f"{cvmrdesc.__version__}+dev",
        "patch_size": PATCH_SIZE,
        "support": support or trained["support"],
        "training_support": trained["support"],
        "max_anisotropy": trained["max_anisotropy"],
        "shape_iterations": check_shape_iterations(
            trained["shape_iterations"] if shape_iterations is None else shape_iterations
        ),
        "descriptor_size": DESCRIPTOR_SIZE,
        "architecture": model.architecture(),
        "recipe": recipe.name if recipe else None,
        "stages": recipe.commands() if recipe else None,
        "training_scenes": [Path(s).name for s in config.get("scenes", [])],
        "training_other_cuts": [Path(s).name for s in config.get("other_cuts", [])] or None,
        "training_steps": ckpt.get("step"),
        "averaged_steps": [source["step"] for source in ckpt["soup"]] if "soup" in ckpt else None,  # train.soup
        "training_epochs": ckpt.get("epoch"),
        "training_minutes": ckpt.get("minutes"),
        "validation_scene": Path(config["val_scene"]).name if config.get("val_scene") else None,
        "teacher": Path(config["teacher"]).name if config.get("teacher") else None,
        "teacher_sha256": ckpt.get("teacher_sha256"),
        "distill_weight": config.get("distill_weight") if config.get("teacher") else None,
        "validation_fpr95": ckpt.get("val_fpr95"),
        "validation_matching_score": ckpt.get("val_matching_score"),
        "sampling": SAMPLINGS.get(sampling, sampling),
        "loss": loss,
        "margin": MARGINS[loss],
        "hybrid_alpha": config.get("hybrid_alpha", HYBRID_ALPHA) if loss == "hybrid" else None,
    }


def _scene_name(path: str) -> str:
    return path.replace("\\", "/").rstrip("/").rpartition("/")[2]


def check_recipe(ckpt: dict, recipe: Recipe) -> None:
    """The checkpoint was trained as ``recipe``'s last training stage trains: the same training scenes (by
    name), validation scene and sampling; and it is a soup (:mod:`train.soup`) exactly when the recipe makes one.

    Raises:
        ValueError: naming the recipe and each entry that differs.
    """
    stage, config = recipe.last_training, ckpt["config"]
    val_scene = stage.option("--val-scene")
    want = {
        "training scenes": [_scene_name(s) for s in stage.option("--scenes") or []],
        "validation scene": _scene_name(val_scene[0]) if val_scene else None,
        "sampling": (stage.option("--sampling") or [TrainConfig.__dataclass_fields__["sampling"].default])[0],
    }
    got = {
        "training scenes": [_scene_name(s) for s in config.get("scenes", [])],
        "validation scene": _scene_name(config["val_scene"]) if config.get("val_scene") else None,
        "sampling": config.get("sampling", config.get("recipe")),  # "recipe" in checkpoints from before
    }
    differ = [f"{key} {got[key]!r}, the recipe's {want[key]!r}" for key in want if got[key] != want[key]]
    souped = any(other.command[0] == "soup" for other in recipe.stages)  # the recipe exports a train.soup mean
    if souped != ("soup" in ckpt):
        differ.append("a soup of checkpoints" if "soup" in ckpt else "a training run's own checkpoint, not a soup")
    if differ:
        raise ValueError(
            f"--recipe {recipe.name}: the checkpoint was not trained by the recipe's last training stage "
            f"({'; '.join(differ)}): export it without --recipe"
        )


def read_metadata(path: str | Path) -> dict:
    """The ``cvmrdesc.*`` metadata of an ONNX file, decoded (keys without the prefix)."""
    proto = onnx.load(str(path), load_external_data=False)
    return {p.key.removeprefix(META_PREFIX): json.loads(p.value) for p in proto.metadata_props}


def sibling_paths(out: Path) -> dict[str, Path]:
    """The three files one export writes: ``out`` (fp32) and its fp16 and int8 siblings."""
    return {precision: out.with_name(out.stem + suffix + ".onnx") for precision, suffix in MODEL_SUFFIXES.items()}


# fp16 rounds every activation; int8 quantizes them: looser, but still a check of the graphs (a broken
# one is off by about 1), while graf and FPR95 check the quality. Unit-length descriptors (0.5.0) read
# higher on this scale: 0.5.0's int8 is 0.113 off at worst, 0.029 on average per descriptor (0.4.0's
# 0.018 and 0.016), the fast network's 0.151 and 0.037, each with graf level with its fp32.
TOLERANCES = {"fp16": 1e-2, "int8": 0.2}


def write_models(
    model: MRDescNet, partial: dict[str, Path], metadata: dict, calibration: str | None
) -> dict[str, float]:
    """Write the three precisions of ``model`` to the ``partial`` paths; their relative parity errors (and
    ``"int8 fused"``'s, where the fused int8 kernels do not saturate)."""
    export(model, partial["fp32"], {**metadata, "precision": "fp32"})
    export(model, partial["fp16"], {**metadata, "precision": "fp16"}, half=True)
    patches = calibration_patches(calibration, metadata["support"], metadata["max_anisotropy"])
    quantize_int8(partial["fp32"], partial["int8"], patches, {**metadata, "precision": "int8"})
    check = real_patches(metadata["support"], max_anisotropy=metadata["max_anisotropy"])
    errors = {k: parity(model, path, check) for k, path in partial.items()}
    if not int8_saturates():  # and the fused kernels, which this CPU's users run (to int8's tolerance)
        errors["int8 fused"] = parity(model, partial["int8"], check, fused_int8=True)
    return errors


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``python -m train export``'s own options (--support, --shape-iterations and --overwrite come from
    :mod:`train.cli`)."""
    p.add_argument("--checkpoint", required=True, help="best.pt (or last.pt) of a training run")
    p.add_argument("--out", required=True, help="the fp32 model; the fp16 and int8 ones are written beside it")
    p.add_argument("--tolerance", type=float, default=1e-4, help="largest relative parity error of fp32")
    p.add_argument("--calibration", help="PS scene whose patches calibrate int8 (default: a scikit-image photo)")
    p.add_argument("--recipe", choices=sorted(RECIPES), help="the recipe the checkpoint was made by (metadata)")


def run_command(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Export as ``args`` say: every input and output checked first, the models moved in after the checks."""
    out = Path(args.out)
    targets = sibling_paths(out)
    inputs = [args.checkpoint] + ([args.calibration] if args.calibration else [])
    try:  # every input and output checked before the export
        model, ckpt = load_checkpoint(args.checkpoint)
        if args.recipe:
            check_recipe(ckpt, RECIPES[args.recipe])
        if args.shape_iterations is not None:
            check_shape_iterations(args.shape_iterations, "--shape-iterations")
        if args.calibration:
            read_ps(args.calibration)
        for target in targets.values():
            check_output(target, inputs, args.overwrite)
    except (ValueError, OSError) as error:
        p.error(str(error))
    except RuntimeError as error:  # load_state_dict: weights of another architecture
        p.error(f"{args.checkpoint}: weights do not fit the architecture of its config ({error})")
    metadata = model_metadata(ckpt, model, args.support, RECIPES.get(args.recipe), args.shape_iterations)
    metadata["checkpoint_sha256"] = file_sha256(args.checkpoint)
    tolerances = {"fp32": args.tolerance, **TOLERANCES}
    # all three are written beside their targets under temporary names and moved in only when every check passed
    with contextlib.ExitStack() as stack:
        partial = {k: stack.enter_context(atomic_file(t, args.overwrite)) for k, t in targets.items()}
        errors = write_models(model, partial, metadata, args.calibration)
        print(json.dumps({"out": str(out), "relative_error": errors, **metadata}, indent=1))
        for precision, error in errors.items():
            if error > tolerances[precision.split()[0]]:
                raise SystemExit(
                    f"{precision}: onnxruntime and torch disagree, relative error {error:.2e}; "
                    f"{', '.join(str(t) for t in targets.values())} left as they were"
                )
