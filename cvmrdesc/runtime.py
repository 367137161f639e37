"""onnxruntime session for the descriptor network: providers, threads, precision and the model's metadata.

The exported model carries what inference needs (patch size, support factor, descriptor size,
version) in its ONNX metadata, so the runtime never hard-codes the training set-up.

The package ships two networks (``variant``): ``standard``, the most correct matches, and ``fast``, a
network of a quarter of the multiply-adds distilled from it (docs/MODEL.md). Each comes three times, all
with float32 input and output: ``mrdesc.onnx`` (fp32), ``mrdesc-fp16.onnx`` (fp16 weights and
arithmetic, for GPUs) and ``mrdesc-int8.onnx`` (statically quantized, QDQ); ``mrdesc-fast*.onnx``
likewise. ``precision="auto"`` takes fp16 under the CUDA provider; under the CPU provider it times fp32
and int8 on this machine once per process and takes int8 only where it is clearly faster
(:func:`fastest_cpu_precision`), and never on x86 CPUs without VNNI, where onnxruntime's fused
int8 kernels saturate (:func:`cvmrdesc.cpu.int8_saturates`): an int8 model asked for there runs unfused
(:func:`unfused_int8`), without saturation but slower than fp32. The extractor's sessions run one thread per call, so
that is the timing that counts: at 1 thread int8 once measured 1.22x faster on a development machine,
so the default can be int8 there (graf 0.473 against fp32's 0.471 for 0.5.0); on the AMX machine it kept fp32.
:class:`OpenVINOSession` runs the same files on OpenVINO (optional).
"""

from __future__ import annotations

import json
import math
import numbers
import os
import sys
import threading
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import onnxruntime as ort

from cvmrdesc.cpu import int8_saturates
from cvmrdesc.patches import SHAPE_ITERATIONS

VARIANTS = {"standard": "mrdesc", "fast": "mrdesc-fast"}  # the shipped networks' file stems
MODEL_SUFFIXES = {"fp32": "", "fp16": "-fp16", "int8": "-int8"}  # each network's files, by precision
PRECISIONS = ("auto", *MODEL_SUFFIXES)
META_PREFIX = "cvmrdesc."
MAX_SHAPE_ITERATIONS = 10  # a bound, so a model file cannot stall compute() with a huge count
# patches per inference call on the CPU, onnxruntime's or OpenVINO's (MRDescExtractor's batch_size=None): the
# activations of a batch of 8 stay in a core's cache. On the AVX-512 EPYC compute() ran 1.12x (fast) and 1.05x
# (standard) batch 32's rate at 2,000 keypoints, 1.07x and 1.05x on track.py's frames (docs/RESULTS.md, Speed);
# earlier sweeps had started at 16. Under other providers (CUDA) the batch of before, not measured here
CPU_BATCH_SIZE = 8
DEVICE_BATCH_SIZE = 32
UNFUSED_INT8 = "session.disable_quant_qdq"  # onnxruntime's session option that keeps QDQ nodes unfused
_PACKAGE = str(Path(__file__).parent) + os.sep  # the separator: not a sibling folder named cvmrdesc-...


def run_in_batches(
    run: Callable[[np.ndarray], np.ndarray], inputs: np.ndarray, batch_size: int, width: int
) -> np.ndarray:
    """``run`` on ``batch_size`` rows of ``inputs`` at a time: (N, ...) -> (N, ``width``) float32, row i for input i."""
    out = np.empty((len(inputs), width), np.float32)
    for start in range(0, len(inputs), batch_size):
        out[start : start + batch_size] = run(inputs[start : start + batch_size])
    return out


def check_integer(name: str, value: object, minimum: int) -> int:
    """``value`` as an int, or a TypeError / ValueError that names the option ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_flag(name: str, value: object) -> bool:
    """``value`` as a bool (Python's or numpy's), or a TypeError that names the option ``name``."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def check_shape_iterations(value: object, name: str = "shape_iterations") -> int:
    """``value`` as a count of Baumberg iterations (1 to :data:`MAX_SHAPE_ITERATIONS`), or a TypeError /
    ValueError naming ``name``."""
    value = check_integer(name, value, minimum=1)
    if value > MAX_SHAPE_ITERATIONS:
        raise ValueError(f"{name} must be at most {MAX_SHAPE_ITERATIONS}, got {value}")
    return value


def check_real(name: str, value: object, rule: str, accept: Callable[[float], bool]) -> float:
    """``value`` as a finite float that ``accept`` takes, or a TypeError / ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {value!r}")
    if not (math.isfinite(value) and accept(float(value))):
        raise ValueError(f"{name} must be finite and {rule}, got {value}")
    return float(value)


def available_cores() -> int:
    """CPU cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def check_providers(providers: object) -> list[str]:
    """A list of onnxruntime provider names, or a TypeError / ValueError.

    A provider that onnxruntime knows but this build lacks (CUDA on a CPU build) is allowed: the
    session falls back to the next one, so one providers list serves every machine.
    """
    if isinstance(providers, str) or not isinstance(providers, (list, tuple)) or not providers:
        raise TypeError(f"providers must be a non-empty list such as ['CPUExecutionProvider'], got {providers!r}")
    known = ort.get_all_providers()
    for provider in providers:
        if provider not in known:
            raise ValueError(f"providers: {provider!r} is not an onnxruntime execution provider; known: {known}")
    return list(providers)


def check_threads(num_threads: object) -> int:
    """``num_threads`` (0 = one per core), clamped with a warning to the cores available."""
    num_threads = check_integer("num_threads", num_threads, minimum=0)
    cores = available_cores()
    if num_threads > cores:
        # more intra-op threads than cores measured 10 to 70 times slower (they spin-wait on each other)
        warnings.warn(
            f"num_threads={num_threads} is more than the {cores} cores here: using {cores}",
            stacklevel=_caller_outside_package(),
        )
        return cores
    return num_threads


def session_options(num_threads: object) -> ort.SessionOptions:
    """onnxruntime options for ``num_threads`` intra-op threads (0: one per core; :func:`check_threads`), one
    inter-op thread (the graphs are one chain) and every graph optimisation."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = check_threads(num_threads)
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return options


def check_variant(variant: object) -> str:
    """``variant`` if it names a shipped network, else a ValueError listing them."""
    if not isinstance(variant, str) or variant not in VARIANTS:
        raise ValueError(f"variant must be one of {tuple(VARIANTS)}, got {variant!r}")
    return variant


def default_model_path(precision: str = "fp32", variant: str = "standard") -> Path:
    """The model of ``precision`` (fp32, fp16 or int8) of network ``variant`` shipped inside the package."""
    if precision not in MODEL_SUFFIXES:
        raise ValueError(f"precision must be one of {sorted(MODEL_SUFFIXES)}, got {precision!r}")
    name = VARIANTS[check_variant(variant)] + MODEL_SUFFIXES[precision] + ".onnx"
    return Path(str(resources.files("cvmrdesc") / "models" / name))


def resolve_precision(precision: str, providers: list[str]) -> str:
    """``auto`` -> fp16 when the CUDA provider leads ``providers``, else fp32 (which the CPU provider then
    may time against int8, :func:`fastest_cpu_precision`); other values pass through."""
    if not isinstance(precision, str) or precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if precision != "auto":
        return precision
    return "fp16" if providers and providers[0] == "CUDAExecutionProvider" else "fp32"


# int8 must beat fp32 by this factor to be picked: near a tie fp32 wins, so a noisy
# measurement does not flip the descriptors between runs
INT8_MARGIN = 1.15
_TIMING_PATCHES = 64
_fastest: dict[tuple, str] = {}
_fastest_lock = threading.Lock()  # extractors built at once in threads would time each other


def _seconds_per_batch(session: ort.InferenceSession, patches: np.ndarray, repeat: int = 3) -> float:
    name = session.get_inputs()[0].name
    session.run(None, {name: patches})  # warm-up: allocations, kernel selection
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        session.run(None, {name: patches})
        times.append(time.perf_counter() - start)
    return min(times)


def fastest_cpu_precision(options: ort.SessionOptions, providers: list[str], variant: str = "standard") -> str:
    """``fp32`` or ``int8``: whichever shipped model of ``variant`` runs a batch of patches faster here,
    int8 only when at least :data:`INT8_MARGIN` times faster. fp32 untimed where the int8 file is not
    installed or the CPU's int8 kernels saturate (:func:`cvmrdesc.cpu.int8_saturates`). Measured once per
    process for each variant, providers and thread count (about 0.3 s on 2 cores), then remembered."""
    if not default_model_path("int8", variant).is_file() or int8_saturates():
        return "fp32"
    key = (variant, tuple(providers), options.intra_op_num_threads)
    with _fastest_lock:
        if key not in _fastest:
            _fastest[key] = _time_cpu_precisions(options, providers, variant)
        return _fastest[key]


def _time_cpu_precisions(options: ort.SessionOptions, providers: list[str], variant: str) -> str:
    sessions = {p: load_onnx(default_model_path(p, variant), options, providers) for p in ("fp32", "int8")}
    size = int(sessions["fp32"].get_inputs()[0].shape[-1])
    patches = np.random.default_rng(0).random((_TIMING_PATCHES, 1, size, size), dtype=np.float32)
    seconds = {precision: _seconds_per_batch(session, patches) for precision, session in sessions.items()}
    return "int8" if seconds["int8"] * INT8_MARGIN < seconds["fp32"] else "fp32"


@dataclass(frozen=True)
class ModelInfo:
    """What the runtime reads from a model file's metadata.

    Attributes:
        version: model version string.
        patch_size: side of the input patch in pixels.
        support: side of the support region in units of ``kp.size``.
        descriptor_size: length of the output descriptor.
        metadata: every ``cvmrdesc.*`` entry, JSON values decoded.
        max_anisotropy: affine shape normalisation the model was trained with (1 = none; models from
            before it lack the entry).
        shape_iterations: Baumberg iterations of the affine shape estimate at inference, chosen on
            validation (models without the entry run the :data:`cvmrdesc.patches.SHAPE_ITERATIONS` they
            were trained with).
    """

    version: str
    patch_size: int
    support: float
    descriptor_size: int
    metadata: dict
    max_anisotropy: float = 1.0
    shape_iterations: int = SHAPE_ITERATIONS


def default_providers() -> list[str]:
    """CUDA first when this onnxruntime build has it, then the CPU."""
    available = ort.get_available_providers()
    return [p for p in ("CUDAExecutionProvider", "CPUExecutionProvider") if p in available]


class UnfusedInt8Warning(RuntimeWarning):
    """An int8 model runs unfused (:func:`unfused_int8`) because this CPU's fused int8 kernels saturate."""


def unfused_int8(options: ort.SessionOptions) -> ort.SessionOptions:
    """Set ``options`` (in place; returned too) to run int8 (QDQ) models unfused: the quantize and dequantize
    nodes stay apart, so the int8 values pass through float32 operators and nothing saturates. This
    reproduced the figures of VNNI's fused kernels: the shipped 0.5.0 int8, run so on an AVX2 CPU, read 2.9%
    of a descriptor's length from fp32 on average and 10.8% at worst, graf 0.473 and FPR95 3.74%, as fused on
    an AVX-512 VNNI one. For CPUs whose fused kernels saturate, and the export's check; no effect on float
    models."""
    options.add_session_config_entry(UNFUSED_INT8, "1")
    return options


def _caller_outside_package() -> int:
    """The ``stacklevel`` of the first caller outside cvmrdesc, for the function that warns: the warning then
    names the user's line, whichever of the package's entry points was called. Under ``python -m cvmrdesc``
    the package is the program and the first caller outside it is runpy, so the package's outermost line is
    named instead."""
    frame, level = sys._getframe(2), 2
    while frame is not None and frame.f_code.co_filename.startswith(_PACKAGE):
        frame, level = frame.f_back, level + 1
    if frame is not None and frame.f_globals.get("__name__") == "runpy":
        level -= 1
    return level


def load_onnx(path: Path, options: ort.SessionOptions, providers: list[str]) -> ort.InferenceSession:
    """An onnxruntime session of ``path``; a file onnxruntime cannot load is a ValueError naming it."""
    try:
        return ort.InferenceSession(str(path), options, providers=providers)
    except Exception as error:  # onnxruntime raises its own unexported types for bad files
        raise ValueError(f"{path} is not an ONNX model onnxruntime can load: {error}") from error


def model_metadata(session: ort.InferenceSession) -> dict:
    """A model's ``cvmrdesc.*`` metadata, the prefix removed, JSON values decoded (others kept as text)."""
    meta = {}
    for key, value in session.get_modelmeta().custom_metadata_map.items():
        if key.startswith(META_PREFIX):
            try:
                meta[key[len(META_PREFIX) :]] = json.loads(value)
            except json.JSONDecodeError:
                meta[key[len(META_PREFIX) :]] = value
    return meta


class DescriptorSession:
    """An onnxruntime session over a descriptor model.

    Args:
        model_path: ONNX file; the shipped model of ``precision`` when None.
        providers: onnxruntime execution providers, in priority order; :func:`default_providers` when None.
        num_threads: intra-op threads for the CPU provider; 0 lets onnxruntime choose (one per core);
            more than the cores available is clamped to them, with a warning.
        precision: which shipped model to load when ``model_path`` is None: fp32, fp16, int8, or auto
            (:func:`resolve_precision`; on the CPU :func:`fastest_cpu_precision`). An int8 model on a CPU whose
            fused int8 kernels saturate runs unfused (:func:`unfused_int8`), slower than fp32, with an
            :class:`UnfusedInt8Warning`.
        variant: which shipped network (:data:`VARIANTS`) when ``model_path`` is None: ``standard`` or ``fast``.

    Raises:
        FileNotFoundError: the model file does not exist.
        IsADirectoryError: ``model_path`` is a folder.
        TypeError: ``providers``, ``num_threads`` or ``precision`` is of the wrong type.
        ValueError: a provider is not in this onnxruntime build, ``num_threads`` < 0, an unknown ``variant``
            or one given with ``model_path``, or the file is
            not a loadable ONNX model, lacks the cvmrdesc metadata, holds metadata of the wrong type,
            or has an input or output shape that disagrees with it.
    """

    _ORT_RUNS_IT = True  # False where onnxruntime only opens and checks the file for another engine

    def __init__(
        self,
        model_path: str | Path | None = None,
        providers: list[str] | None = None,
        num_threads: int = 0,
        precision: str = "auto",
        variant: str = "standard",
    ):
        providers = default_providers() if providers is None else check_providers(providers)
        resolved = resolve_precision(precision, providers)
        variant = check_variant(variant)
        if model_path is not None and variant != "standard":
            raise ValueError(f"variant={variant!r} names a shipped network: leave it out with model_path")
        path = Path(model_path) if model_path is not None else default_model_path(resolved, variant)
        if path.is_dir():
            raise IsADirectoryError(f"model_path {path} is a folder, not an ONNX model file")
        if not path.is_file():
            raise FileNotFoundError(f"descriptor model not found: {path}")
        options = session_options(num_threads)
        # fused, the int8 kernels would clip (27% of a descriptor's length off at worst); not for other providers
        # (TensorRT and the like): the unfused graph would hand them float weights instead of their int8 path
        if int8_saturates() and providers[0] in ("CPUExecutionProvider", "CUDAExecutionProvider"):
            unfused_int8(options)
        if model_path is None and precision == "auto" and providers[0] == "CPUExecutionProvider":
            resolved = fastest_cpu_precision(options, providers, variant)
            path = default_model_path(resolved, variant)
        self.session = load_onnx(path, options, providers)
        if model_path is None and precision == "auto" and self.session.get_providers()[0] != providers[0]:
            # the CUDA provider was asked for but did not load: the CPU runs the fp32 model instead
            resolved, path = "fp32", default_model_path("fp32", variant)
            self.session = load_onnx(path, options, providers)
        self.path, self.precision = path, resolved
        self.info = self._read_info()
        on_cpu = self.providers[0] == "CPUExecutionProvider"
        if self._ORT_RUNS_IT and self.info.metadata.get("precision") == "int8" and on_cpu and int8_saturates():
            warnings.warn(
                f"{path.name} is an int8 model and this CPU has no VNNI (or its flags cannot be read): "
                "onnxruntime's fused int8 kernels would saturate here, so it runs unfused, slower than fp32 "
                "(precision='fp32')",
                UnfusedInt8Warning,
                stacklevel=_caller_outside_package(),
            )
        self._input = self.session.get_inputs()[0].name
        self._check_output()

    def _read_info(self) -> ModelInfo:
        meta = model_metadata(self.session)
        missing = {"version", "patch_size", "support", "descriptor_size"} - meta.keys()
        if missing:
            raise ValueError(f"{self.path} is not a cvmrdesc model: metadata lacks {sorted(missing)}")
        info = ModelInfo(
            str(meta["version"]),
            self._entry(meta, "patch_size", int),
            self._entry(meta, "support", float),
            self._entry(meta, "descriptor_size", int),
            meta,
            self._entry({"max_anisotropy": 1.0, **meta}, "max_anisotropy", float),
            self._entry({"shape_iterations": SHAPE_ITERATIONS, **meta}, "shape_iterations", int),
        )
        if info.max_anisotropy < 1:
            raise ValueError(f"{self.path}: metadata {META_PREFIX}max_anisotropy = {info.max_anisotropy} is below 1")
        if info.shape_iterations > MAX_SHAPE_ITERATIONS:
            raise ValueError(
                f"{self.path}: metadata {META_PREFIX}shape_iterations = {info.shape_iterations} is above "
                f"{MAX_SHAPE_ITERATIONS}"
            )
        shape = self.session.get_inputs()[0].shape
        if list(shape[1:]) != [1, info.patch_size, info.patch_size]:
            raise ValueError(f"{self.path}: input shape {shape} does not match patch_size {info.patch_size}")
        return info

    def _entry(self, meta: dict, key: str, kind: type) -> int | float:
        """Metadata entry ``key`` as a positive finite ``kind``, or a ValueError naming the file and key."""
        value = meta[key]
        if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0:
            if kind is float or float(value).is_integer():
                return kind(value)
        raise ValueError(f"{self.path}: metadata {META_PREFIX}{key} = {value!r} is not a positive {kind.__name__}")

    def _check_output(self) -> None:
        """Run one blank patch: a model whose output is not (1, descriptor_size) fails here, not in compute."""
        size = self.info.patch_size
        shape = np.shape(self.session.run(None, {self._input: np.zeros((1, 1, size, size), np.float32)})[0])
        if shape != (1, self.info.descriptor_size):
            raise ValueError(
                f"{self.path}: output shape {shape} for one patch disagrees with its metadata "
                f"{META_PREFIX}descriptor_size = {self.info.descriptor_size}"
            )

    @property
    def providers(self) -> list[str]:
        return self.session.get_providers()

    def run(self, patches: np.ndarray) -> np.ndarray:
        """(B, P, P) float32 patches -> (B, D) float32 descriptors."""
        return self.session.run(None, {self._input: patches[:, None]})[0]

    def run_batched(self, patches: np.ndarray, batch_size: int) -> np.ndarray:
        """(N, P, P) float32 patches -> (N, D) float32 descriptors, ``batch_size`` patches per call."""
        return run_in_batches(self.run, patches, batch_size, self.info.descriptor_size)


BACKENDS = ("onnxruntime", "openvino")


class OpenVINOSession(DescriptorSession):
    """The same model file run by OpenVINO's CPU plugin (extra ``cvmrdesc[openvino]``).

    The file is opened and checked by onnxruntime first (metadata, shapes), then compiled by OpenVINO
    for a static batch of ``batch_size`` (the network's view reshape needs a fixed batch; shorter
    batches are padded). With ``streams`` > 1 OpenVINO runs that many inferences at once, one for each
    thread that calls :meth:`run` (each thread gets its own infer request). With ``precision="auto"``
    OpenVINO picks its own arithmetic: bfloat16 on CPUs with AMX (inference measured 1.75x onnxruntime fp32
    on a 2-core Sapphire Rapids, relative error 1.2e-2, about int8's), float32 elsewhere, AVX-512 BF16
    without AMX included (an AMD EPYC, 2026-12-24); ``precision="fp32"`` asks for float32 throughout.
    :attr:`precision` says what runs (``bf16``, ``fp32``, ``fp16`` or ``int8``).

    Raises:
        ImportError: OpenVINO is not installed.
        ValueError: as :class:`DescriptorSession`, or ``providers`` given (OpenVINO has none).
    """

    _ORT_RUNS_IT = False

    def __init__(
        self,
        model_path: str | Path | None = None,
        providers: list[str] | None = None,
        num_threads: int = 0,
        precision: str = "auto",
        batch_size: int = CPU_BATCH_SIZE,
        streams: int = 1,
        variant: str = "standard",
    ):
        import openvino

        if providers is not None:
            raise ValueError("providers are onnxruntime's: leave them out with backend='openvino'")
        threads = check_threads(num_threads)
        # OpenVINO chooses its own arithmetic for auto (below): the float32 file is its input
        precision = "fp32" if precision == "auto" else precision
        super().__init__(model_path, ["CPUExecutionProvider"], 1, precision=precision, variant=variant)
        self.batch_size = check_integer("batch_size", batch_size, minimum=1)
        core = openvino.Core()
        model = core.read_model(str(self.path))
        model.reshape([self.batch_size, 1, self.info.patch_size, self.info.patch_size])
        streams = check_integer("streams", streams, minimum=1)
        config = {"PERFORMANCE_HINT": "LATENCY"}
        if streams > 1:
            config = {"PERFORMANCE_HINT": "THROUGHPUT", "NUM_STREAMS": streams}
        if threads:
            config["INFERENCE_NUM_THREADS"] = threads
        if precision == "fp32":
            config["INFERENCE_PRECISION_HINT"] = "f32"
        compiled = core.compile_model(model, "CPU", config)
        if self.precision == "fp32" and compiled.get_property("INFERENCE_PRECISION_HINT").get_type_name() == "bf16":
            self.precision = "bf16"
        self._compiled, self._output = compiled, compiled.output(0)
        self._per_thread = threading.local()  # an infer request and its padded input, for each calling thread

    @property
    def providers(self) -> list[str]:
        return ["OpenVINO CPU"]

    def run(self, patches: np.ndarray) -> np.ndarray:
        """(B, P, P) float32 patches -> (B, D) float32 descriptors, in static batches of ``batch_size``."""
        mine = self._per_thread
        if not hasattr(mine, "request"):
            mine.request = self._compiled.create_infer_request()
            mine.pad = np.zeros((self.batch_size, 1, self.info.patch_size, self.info.patch_size), np.float32)
        out = np.empty((len(patches), self.info.descriptor_size), np.float32)
        for start in range(0, len(patches), self.batch_size):
            chunk = patches[start : start + self.batch_size]
            mine.pad[: len(chunk), 0] = chunk
            mine.pad[len(chunk) :] = 0.0
            out[start : start + len(chunk)] = mine.request.infer({0: mine.pad})[self._output][: len(chunk)]
        return out


def open_session(
    backend: str,
    model_path: str | Path | None,
    providers: list[str] | None,
    num_threads: int,
    precision: str,
    batch_size: int,
    workers: int = 1,
    variant: str = "standard",
) -> DescriptorSession:
    """A session of ``backend`` (``onnxruntime`` or ``openvino``) over the model, for ``workers`` threads
    that call it at once: onnxruntime then runs each call on its caller's thread alone (``num_threads``
    is ignored), OpenVINO on as many streams over its ``num_threads``."""
    if backend == "onnxruntime":
        threads = 1 if workers > 1 else num_threads
        return DescriptorSession(model_path, providers, threads, precision=precision, variant=variant)
    if backend == "openvino":
        try:
            return OpenVINOSession(
                model_path, providers, num_threads, precision, batch_size, streams=workers, variant=variant
            )
        except ImportError as error:
            raise ValueError("backend='openvino' needs OpenVINO: pip install 'cvmrdesc[openvino]'") from error
    raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
