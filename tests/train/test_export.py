import json

import cv2
import numpy as np
import pytest
import torch

from cvmrdesc import MRDescExtractor
from cvmrdesc.cpu import int8_saturates
from cvmrdesc.patches import PatchSampler, keypoint_geometry, to_gray_float
from cvmrdesc.runtime import DescriptorSession
from tests.helpers import train_command
from train.export import export, model_metadata, parity, quantize_int8, real_patches
from train.model import Architecture, MRDescNet
from train.recipes import RECIPES

FIRST = Architecture(pool_after=(2, 3), head_kernels=(3, 3))  # the 0.1.0 network


def test_export_parity_and_metadata_round_trip(tmp_path, photo):
    torch.manual_seed(0)
    model = MRDescNet(FIRST).eval()
    ckpt = {
        "config": {"architecture": FIRST.to_dict(), "sampling": "mined"},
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
    assert info.shape_iterations == 3  # the training patches' unless the export is told otherwise
    export(model, tmp_path / "one.onnx", model_metadata(ckpt, model, shape_iterations=1))
    assert DescriptorSession(tmp_path / "one.onnx").info.shape_iterations == 1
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
    model = MRDescNet().eval()
    patches = real_patches(9.0, 128)
    with torch.no_grad():  # realistic batch-norm statistics, so the int8 ranges are not degenerate
        model.train()(torch.from_numpy(patches[:, None]))
    model.eval()
    metadata = {"version": "t", "patch_size": 96, "support": 9.0, "descriptor_size": 128}
    export(model, tmp_path / "m.onnx", metadata)
    export(model, tmp_path / "m16.onnx", metadata, half=True)
    quantize_int8(tmp_path / "m.onnx", tmp_path / "m8.onnx", patches, {**metadata, "precision": "int8"})
    assert parity(model, tmp_path / "m16.onnx", patches) < 5e-3
    int8 = DescriptorSession(tmp_path / "m8.onnx").info
    assert int8.metadata["precision"] == "int8" and int8.max_anisotropy == 1.0  # no entry: square regions
    assert parity(model, tmp_path / "m8.onnx", patches) < 0.1  # unfused: the same on every CPU
    if not int8_saturates():  # fused kernels that add in 32 bits agree (an AVX2 EPYC's, which clip, read 0.43)
        assert parity(model, tmp_path / "m8.onnx", patches, fused_int8=True) < 0.1


def training_checkpoint(path, **extra) -> None:
    """A checkpoint laid out as train.training saves best.pt (tensors and plain data only)."""
    from dataclasses import asdict

    from train.training import TrainConfig

    config = TrainConfig(out="runs/x", scenes=["scenes/a"])
    torch.manual_seed(0)
    model = MRDescNet(config.architecture).eval()
    ckpt = {"model": model.state_dict(), "config": asdict(config), "step": 3, "support": 9.0, "max_anisotropy": 1.0}
    torch.save({**ckpt, "epoch": 1, "minutes": 0.1, "val_fpr95": 0.2, "val_matching_score": None, **extra}, path)


def test_crafted_checkpoint_is_refused_and_not_run(tmp_path, capsys):
    from tests.helpers import crafted_torch_file
    from train.checkpoint import CheckpointError
    from train.export import load_checkpoint

    marker = tmp_path / "marker"
    path = crafted_torch_file(tmp_path / "best.pt", marker, "model", config={"bank_channels": [16, 32, 32]})
    with pytest.raises(CheckpointError, match="best.pt"):
        load_checkpoint(path)
    with pytest.raises(SystemExit) as exit_info:
        train_command(["export", "--checkpoint", str(path), "--out", str(tmp_path / "models" / "m.onnx")])
    assert exit_info.value.code == 2 and "best.pt" in capsys.readouterr().err
    assert not marker.exists() and not (tmp_path / "models").exists()


def fast_export(monkeypatch) -> None:
    """Calibrate and check on few patches, to keep the CLI tests short."""
    import train.export as module

    patches = real_patches(9.0, 64)
    monkeypatch.setattr(module, "calibration_patches", lambda *a, **k: patches)
    monkeypatch.setattr(module, "real_patches", lambda *a, **k: patches)


def test_export_cli_replaces_the_models_only_with_overwrite_and_after_every_check(tmp_path, monkeypatch, capsys):
    import train.export as module

    fast_export(monkeypatch)
    training_checkpoint(tmp_path / "best.pt")
    models = tmp_path / "models"
    models.mkdir()
    names = ("m.onnx", "m-fp16.onnx", "m-int8.onnx")
    for name in names:
        (models / name).write_bytes(b"shipped " + name.encode())
    before = {name: (models / name).read_bytes() for name in names}
    command = ["export", "--checkpoint", str(tmp_path / "best.pt"), "--out", str(models / "m.onnx")]
    with pytest.raises(SystemExit) as exit_info:  # existing models: refused without --overwrite, before any work
        train_command(command)
    assert exit_info.value.code == 2 and "--overwrite" in capsys.readouterr().err

    # a failing parity check (here of int8) leaves all three models as they were, and no temporary file
    real_parity = module.parity
    monkeypatch.setattr(
        module, "parity", lambda model, path, p, **kw: 1.0 if "int8" in str(path) else real_parity(model, path, p, **kw)
    )
    with pytest.raises(SystemExit, match="int8"):
        train_command([*command, "--overwrite"])
    assert {name: (models / name).read_bytes() for name in names} == before
    assert sorted(p.name for p in models.iterdir()) == sorted(names)

    # where the fused int8 kernels do not saturate, they are checked too
    checked = []

    def spy(model, path, p, **kw):  # the fused check's figure stubbed: this CPU's kernels may saturate
        checked.append(("int8" in str(path), kw))
        return 0.0 if kw else real_parity(model, path, p)

    monkeypatch.setattr(module, "parity", spy)
    monkeypatch.setattr(module, "int8_saturates", lambda: False)
    train_command([*command, "--overwrite"])
    assert [kw for int8, kw in checked if int8] == [{}, {"fused_int8": True}]
    monkeypatch.setattr(module, "int8_saturates", lambda: True)
    checked.clear()
    train_command([*command, "--overwrite"])
    assert [kw for int8, kw in checked if int8] == [{}]
    assert sorted(p.name for p in models.iterdir()) == sorted(names)
    for name, precision in zip(names, ("fp32", "fp16", "int8")):
        info = DescriptorSession(models / name).info
        assert info.metadata["precision"] == precision and info.support == 9.0 and info.metadata["training_steps"] == 3
        assert info.shape_iterations == 3
    with pytest.raises(SystemExit) as exit_info:
        train_command([*command, "--overwrite", "--shape-iterations", "0"])
    assert exit_info.value.code == 2 and "--shape-iterations" in capsys.readouterr().err
    train_command([*command, "--overwrite", "--shape-iterations", "1"])  # chosen on validation: in all three
    assert {DescriptorSession(models / name).info.shape_iterations for name in names} == {1}


def test_metadata_has_the_version_and_the_recipe_without_paths(tmp_path):
    import cvmrdesc
    from train.export import load_checkpoint

    training_checkpoint(tmp_path / "best.pt")
    model, ckpt = load_checkpoint(tmp_path / "best.pt")
    assert model.architecture() == MRDescNet().architecture()  # rebuilt from the checkpoint's architecture
    plain = model_metadata(ckpt, model)
    assert plain["version"] == f"{cvmrdesc.__version__}+dev" and plain["recipe"] is None  # not the shipped one
    recipe = RECIPES["mrdesc-0.4.0"]
    metadata = model_metadata(ckpt, model, recipe=recipe)
    assert metadata["version"] == "0.4.0" and metadata["recipe"] == "mrdesc-0.4.0"
    assert metadata["stages"] == recipe.commands() and metadata["stages"][-1].startswith("python -m train export")
    text = json.dumps(metadata)
    assert str(tmp_path) not in text and "/work" not in text and "runs/x" not in text


def test_legacy_checkpoint_with_flat_architecture_fields_still_exports(tmp_path):
    from dataclasses import asdict

    from train.export import load_checkpoint
    from train.training import TrainConfig

    config = asdict(TrainConfig(out="runs/x", scenes=["scenes/a"]))
    flat = {**{k: v for k, v in config.items() if k != "architecture"}, **FIRST.to_dict()}
    flat["bank_channels"] = list(flat["bank_channels"])
    torch.save({"model": MRDescNet(FIRST).state_dict(), "config": flat}, tmp_path / "old.pt")
    model, _ = load_checkpoint(tmp_path / "old.pt")
    assert model.architecture() == FIRST.to_dict()


def test_0_1_0_checkpoint_with_bank_channels_alone_still_exports(tmp_path):
    from train.export import load_checkpoint

    old = Architecture(pool_after=(2, 3), head_kernels=(3, 3))  # what the 0.1.0 loader defaulted to
    config = {"bank_channels": [16, 32, 32], "support": 9.0, "scenes": ["scenes/a"]}
    torch.save({"model": MRDescNet(old).state_dict(), "config": config}, tmp_path / "old.pt")
    model, _ = load_checkpoint(tmp_path / "old.pt")
    assert model.architecture() == old.to_dict()


def test_export_with_a_recipe_refuses_a_checkpoint_trained_otherwise(tmp_path, monkeypatch, capsys):
    from train.export import check_recipe, load_checkpoint

    recipe = RECIPES["mrdesc-0.4.0"]
    stage = recipe.last_training
    scenes = stage.argv("/data", "/work")[stage.command.index("--scenes") + 1 : stage.command.index("--val-scene")]
    val = stage.argv("/data", "/work")[stage.command.index("--val-scene") + 1]
    training_checkpoint(tmp_path / "best.pt")  # trained on scenes/a, no validation scene
    _, ckpt = load_checkpoint(tmp_path / "best.pt")
    fitting = {**ckpt, "config": {**ckpt["config"], "scenes": scenes, "val_scene": val}}
    check_recipe(fitting, recipe)  # the recipe's own run: accepted
    with pytest.raises(ValueError, match="sampling 'mined'"):
        check_recipe({**fitting, "config": {**fitting["config"], "sampling": "mined"}}, recipe)
    with pytest.raises(SystemExit) as exit_info:
        out = tmp_path / "models" / "m.onnx"
        train_command(["export", "--checkpoint", tmp_path / "best.pt", "--out", out, "--recipe", recipe.name])
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and "training scenes" in err and "validation scene" in err
    assert not (tmp_path / "models").exists()


def test_a_triplet_trained_network_exports_unit_length_descriptors_and_records_its_loss(tmp_path):
    torch.manual_seed(0)
    spec = Architecture(unit_length=True)
    model = MRDescNet(spec).eval()
    ckpt = {"config": {"architecture": spec.to_dict(), "sampling": "hardest", "loss": "triplet"}, "support": 9.0}
    path = tmp_path / "m.onnx"
    export(model, path, model_metadata(ckpt, model))
    info = DescriptorSession(path).info
    assert info.metadata["loss"] == "triplet" and info.metadata["margin"] == 1.0
    assert info.metadata["hybrid_alpha"] is None
    assert info.metadata["architecture"]["unit_length"] is True
    patches = real_patches(9.0, 8)
    np.testing.assert_allclose(np.linalg.norm(DescriptorSession(path).run(patches), axis=1), 1.0, atol=1e-5)
    assert parity(model, path, patches) < 1e-4
    older = model_metadata({"config": {"architecture": Architecture().to_dict()}}, MRDescNet())
    assert older["loss"] == "contrastive" and older["margin"] == 2.0  # checkpoints from before the option
    hybrid = {"architecture": spec.to_dict(), "loss": "hybrid"}
    assert model_metadata({"config": hybrid}, model)["hybrid_alpha"] == 2.0  # from before --hybrid-alpha: HyNet's
    assert model_metadata({"config": {**hybrid, "hybrid_alpha": 4.0}}, model)["hybrid_alpha"] == 4.0
