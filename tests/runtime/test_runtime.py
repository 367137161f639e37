import warnings
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from cvmrdesc import MRDescExtractor, runtime
from cvmrdesc.runtime import VARIANTS, DescriptorSession, default_model_path, default_providers, resolve_precision
from train.export import TOLERANCES, real_patches
from train.recipes import RECIPES


@pytest.mark.parametrize("variant", VARIANTS)
def test_shipped_model_metadata(variant):
    session = DescriptorSession(num_threads=1, precision="fp32", variant=variant)
    info = session.info
    assert default_model_path(variant=variant).is_file() and session.path == default_model_path(variant=variant)
    assert session.path.name == f"{VARIANTS[variant]}.onnx"
    assert info.patch_size == 96 and info.descriptor_size == 128 and info.support > 0
    assert info.version and info.metadata["recipe"] == f"mrdesc-{info.version}"
    assert info.metadata["stages"] == RECIPES[info.metadata["recipe"]].commands()  # the recipe as written now
    assert not any("/work/" in str(value) or "/root/" in str(value) for value in info.metadata.values())  # no paths
    assert session.providers[-1] == "CPUExecutionProvider"
    out = session.run(np.random.default_rng(0).random((3, 96, 96), np.float32))
    assert out.shape == (3, 128) and out.dtype == np.float32


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("precision", ["fp16", "int8"])
def test_shipped_precisions_agree_with_fp32(precision, variant):
    fp32 = DescriptorSession(precision="fp32", num_threads=1, variant=variant)
    patches = real_patches(fp32.info.support, 256, fp32.info.max_anisotropy)  # the export's parity check
    reference = fp32.run(patches)
    session = DescriptorSession(precision=precision, num_threads=1, variant=variant)
    assert session.path == default_model_path(precision, variant) and session.info.metadata["precision"] == precision
    out = session.run(patches)
    assert out.shape == (256, 128) and out.dtype == np.float32
    assert np.abs(out - reference).max() / np.abs(reference).max() < TOLERANCES[precision]


def test_the_variants_are_different_networks_and_an_unknown_one_is_refused():
    patches = np.random.default_rng(0).random((8, 96, 96), np.float32)
    standard, fast = (DescriptorSession(precision="fp32", num_threads=1, variant=v) for v in ("standard", "fast"))
    assert standard.info.metadata["architecture"] != fast.info.metadata["architecture"]
    assert standard.info.version != fast.info.version
    assert not np.allclose(standard.run(patches), fast.run(patches), atol=0.05)
    with pytest.raises(ValueError, match=r"variant must be one of \('standard', 'fast'\), got 'tiny'"):
        DescriptorSession(variant="tiny")
    with pytest.raises(ValueError, match="variant='fast' names a shipped network: leave it out with model_path"):
        DescriptorSession(default_model_path(), variant="fast")


def test_auto_precision_is_fp16_under_cuda_and_fp32_on_cpu():
    assert resolve_precision("auto", ["CUDAExecutionProvider", "CPUExecutionProvider"]) == "fp16"
    assert resolve_precision("auto", ["CPUExecutionProvider"]) == "fp32"
    assert resolve_precision("int8", ["CUDAExecutionProvider"]) == "int8"
    with pytest.raises(ValueError, match="precision"):
        resolve_precision("fp8", ["CPUExecutionProvider"])


@pytest.mark.parametrize(("int8_seconds", "expected"), [(0.5, "int8"), (0.9, "fp32"), (1.5, "fp32")])
def test_auto_on_the_cpu_takes_int8_only_when_measured_clearly_faster(monkeypatch, int8_seconds, expected):
    measured = []

    def seconds_per_batch(session, patches):
        measured.append(patches.shape)
        return 1.0 if len(measured) == 1 else int8_seconds  # fp32 is timed first

    monkeypatch.setattr(runtime, "_fastest", {})
    monkeypatch.setattr(runtime, "_seconds_per_batch", seconds_per_batch)
    monkeypatch.setattr(runtime, "int8_saturates", lambda: False)  # as on a CPU with VNNI
    session = DescriptorSession(num_threads=1)
    assert session.precision == expected and session.path == default_model_path(expected)
    assert measured == [(64, 1, 96, 96)] * 2
    DescriptorSession(num_threads=1)  # remembered: not timed again
    assert len(measured) == 2
    DescriptorSession(num_threads=2)  # another thread count is another measurement
    assert len(measured) == 4


def test_auto_without_the_int8_file_is_fp32_untimed(monkeypatch, tmp_path):
    shipped = runtime.default_model_path

    def without_int8(precision="fp32", variant="standard"):
        return tmp_path / "no.onnx" if precision == "int8" else shipped(precision, variant)

    monkeypatch.setattr(runtime, "default_model_path", without_int8)
    monkeypatch.setattr(runtime, "_fastest", {})
    monkeypatch.setattr(runtime, "_seconds_per_batch", lambda *args: pytest.fail("timed without an int8 model"))
    assert DescriptorSession(num_threads=1).precision == "fp32"


def test_without_vnni_auto_is_fp32_untimed_and_int8_asked_for_warns(monkeypatch):
    monkeypatch.setattr(runtime, "_fastest", {})
    monkeypatch.setattr(runtime, "_seconds_per_batch", lambda *args: pytest.fail("timed on a saturating CPU"))
    monkeypatch.setattr(runtime, "int8_saturates", lambda: True)
    assert DescriptorSession(num_threads=1).precision == "fp32"
    with pytest.warns(RuntimeWarning, match="mrdesc-int8.onnx is an int8 model and this CPU has no VNNI"):
        DescriptorSession(precision="int8", num_threads=1)
    monkeypatch.setattr(runtime, "int8_saturates", lambda: False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        DescriptorSession(precision="int8", num_threads=1)


def test_a_warning_under_python_m_names_the_package_line_not_runpys():
    # python -m cvmrdesc: runpy calls __main__.py, whose call into the package warns
    main = str(Path(runtime.__file__).parent / "__main__.py")
    package: dict = {"__name__": "cvmrdesc.__main__", "runtime": runtime, "warnings": warnings}
    source = (
        "def warn():\n    warnings.warn('x', stacklevel=runtime._caller_outside_package())\n\ndef main():\n    warn()\n"
    )
    exec(compile(source, main, "exec"), package)
    runpy: dict = {"__name__": "runpy", "main": package["main"]}
    exec(compile("def run_module():\n    main()\n", "<frozen runpy>", "exec"), runpy)
    with pytest.warns(UserWarning) as record:
        runpy["run_module"]()
    assert (record[0].filename, record[0].lineno) == (main, 5)  # main()'s call, not runpy's line
    with pytest.warns(UserWarning) as record:
        package["main"]()  # called from here, outside the package: this line is named
    assert record[0].filename == __file__


@pytest.mark.parametrize("variant", ["standard", "fast"])
def test_int8_where_its_kernels_saturate_runs_unfused(monkeypatch, variant):
    # the quantize/dequantize nodes unfused: int8 values through float32 operators, nothing saturates
    patches = real_patches(9.0, 256, max_anisotropy=3.0)  # the export's check patches
    options = runtime.unfused_int8(ort.SessionOptions())
    path = str(default_model_path("int8", variant))
    reference = ort.InferenceSession(path, options, providers=["CPUExecutionProvider"])
    want = reference.run(None, {"patches": patches[:, None]})[0]
    fp32 = DescriptorSession(precision="fp32", variant=variant, num_threads=1).run(patches)
    monkeypatch.setattr(runtime, "int8_saturates", lambda: True)
    with pytest.warns(RuntimeWarning, match="runs unfused, slower than fp32") as record:
        extractor = MRDescExtractor.create(precision="int8", variant=variant, num_threads=1)
    unfused = [warning for warning in record if "runs unfused" in str(warning.message)]
    assert [warning.filename for warning in unfused] == [__file__]  # the caller's line, not the package's
    session = extractor.session
    assert session.session.get_session_options().get_session_config_entry(runtime.UNFUSED_INT8) == "1"
    got = session.run(patches)
    np.testing.assert_allclose(got, want, atol=1e-5)
    # within the export's check of fp32: the fused kernels of an AVX2 EPYC read 0.19 and 0.29 on these patches
    assert np.abs(got - fp32).max() / np.abs(fp32).max() < TOLERANCES["int8"]


def test_auto_is_timed_only_for_the_shipped_models_under_the_cpu_provider(monkeypatch):
    monkeypatch.setattr(runtime, "fastest_cpu_precision", lambda *args: pytest.fail("timed"))
    assert DescriptorSession(num_threads=1, precision="fp32").precision == "fp32"
    assert (
        DescriptorSession(model_path=runtime.default_model_path("int8"), num_threads=1).path.name == "mrdesc-int8.onnx"
    )


def test_default_providers_end_with_cpu():
    assert default_providers()[-1] == "CPUExecutionProvider"


def test_foreign_onnx_file_is_rejected(tmp_path):
    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", 1, 96, 96])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", 1, 96, 96])
    model = helper.make_model(
        helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y]),
        opset_imports=[helper.make_opsetid("", 17)],
    )
    path = tmp_path / "foreign.onnx"
    onnx.save(model, str(path))
    with pytest.raises(ValueError, match="not a cvmrdesc model"):
        DescriptorSession(path)


def test_auto_falls_back_to_fp32_when_cuda_does_not_load():
    if "CUDAExecutionProvider" in ort.get_available_providers():
        pytest.skip("this onnxruntime build has CUDA: the fallback needs a machine without it")
    session = DescriptorSession(providers=["CUDAExecutionProvider", "CPUExecutionProvider"], num_threads=1)
    assert session.providers == ["CPUExecutionProvider"]
    assert session.precision == "fp32" and session.path == default_model_path("fp32")
