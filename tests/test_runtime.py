import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from cvmrdesc.runtime import DescriptorSession, default_model_path, default_providers


def test_shipped_model_metadata():
    session = DescriptorSession(num_threads=1)
    info = session.info
    assert default_model_path().is_file()
    assert info.patch_size == 96 and info.descriptor_size == 128 and info.support > 0
    assert info.version and "training_command" in info.metadata
    assert session.providers[-1] == "CPUExecutionProvider"
    out = session.run(np.random.default_rng(0).random((3, 96, 96), np.float32))
    assert out.shape == (3, 128) and out.dtype == np.float32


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
