import json

import cv2
import numpy as np
import torch

from cvmrdesc import MRDescExtractor
from cvmrdesc.patches import PatchSampler, keypoint_geometry, to_gray_float
from cvmrdesc.runtime import DescriptorSession
from train.export import export, model_metadata, parity, quantize_int8, real_patches
from train.model import MRDescNet


def test_export_parity_and_metadata_round_trip(tmp_path, photo):
    torch.manual_seed(0)
    model = MRDescNet().eval()
    ckpt = {
        "config": {"bank_channels": [16, 32, 32], "command": ["python", "-m", "train.train"], "recipe": "mined"},
        "support": 11.0,
        "max_anisotropy": 2.0,
        "step": 5,
    }
    path = tmp_path / "m.onnx"
    export(model, path, model_metadata(ckpt, model))
    patches = real_patches(11.0, 64)
    assert patches.shape == (64, 96, 96) and patches.std() > 0.05
    assert parity(model, path, patches) < 1e-4
    info = DescriptorSession(path).info
    assert info.support == 11.0 and info.metadata["training_steps"] == 5
    assert info.metadata["architecture"]["pool_after"] == [2, 3]
    json.dumps(info.metadata)
    # the runtime takes its support region from the file
    extractor = MRDescExtractor.create(model_path=path)
    assert extractor.support == 11.0 and info.max_anisotropy == extractor.max_anisotropy == 2.0
    keypoints = cv2.SIFT_create(20).detect(photo, None)
    shaped = PatchSampler(to_gray_float(photo), 11.0, max_anisotropy=2.0)(keypoint_geometry(keypoints))
    descriptors = extractor.compute(photo, keypoints)[1]
    np.testing.assert_allclose(descriptors, DescriptorSession(path).run(shaped), atol=1e-5)
    square = MRDescExtractor.create(model_path=path, max_anisotropy=1)
    assert np.abs(square.compute(photo, keypoints)[1] - descriptors).max() > 1e-3
    out = DescriptorSession(path).run(patches[:3])
    with torch.no_grad():
        np.testing.assert_allclose(out, model(torch.from_numpy(patches[:3, None])).numpy(), rtol=1e-4, atol=1e-5)


def test_fp16_and_int8_siblings_stay_close_to_fp32(tmp_path):
    torch.manual_seed(0)
    model = MRDescNet(pool_after=(1, 2), head_kernels=(1, 3)).eval()
    patches = real_patches(9.0, 128)
    with torch.no_grad():  # realistic batch-norm statistics, so the int8 ranges are not degenerate
        model.train()(torch.from_numpy(patches[:, None]))
    model.eval()
    metadata = {"version": "t", "patch_size": 96, "support": 9.0, "descriptor_size": 128}
    export(model, tmp_path / "m.onnx", metadata)
    export(model, tmp_path / "m16.onnx", metadata, half=True)
    quantize_int8(tmp_path / "m.onnx", tmp_path / "m8.onnx", patches, {**metadata, "precision": "int8"})
    assert parity(model, tmp_path / "m16.onnx", patches) < 5e-3
    assert parity(model, tmp_path / "m8.onnx", patches) < 0.1
    int8 = DescriptorSession(tmp_path / "m8.onnx").info
    assert int8.metadata["precision"] == "int8" and int8.max_anisotropy == 1.0  # no entry: square regions
