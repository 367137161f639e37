"""A checkpoint rebuilt from the shipped ONNX model computes the ONNX model's function."""

import numpy as np
import pytest
import torch

from cvmrdesc.runtime import DescriptorSession, default_model_path
from train.__main__ import main, stage_complete
from train.checkpoint import load_weights
from train.export import real_patches
from train.model import MRDescNet
from train.onnx_import import network_from_onnx
from train.recipes import Stage


def test_rebuilt_network_matches_onnxruntime_and_trains_from_batch_statistics():
    patches = real_patches(9.0, 512, 3.0)
    net = network_from_onnx(default_model_path(), patches)
    # fp32 asked for: "auto" takes int8 where it times faster (seen under load on a CPU with VNNI)
    reference = DescriptorSession(num_threads=1, precision="fp32").run_batched(patches[256:], 64)  # unseen patches
    with torch.no_grad():
        ours = net.eval()(torch.from_numpy(patches[256:, None])).numpy()
        trained = net.train()(torch.from_numpy(patches[256:, None])).numpy()
    assert np.abs(ours - reference).max() / np.abs(reference).max() < 1e-4
    # batch statistics of other patches move rows by a fraction of the margin (2), not past it
    assert 0 < np.linalg.norm(trained - reference, axis=1).mean() < 1.0


def test_cli_writes_a_checkpoint_for_init_and_refuses_to_replace_it(tmp_path, capsys):
    out = tmp_path / "m.pt"
    main(["import-onnx", str(default_model_path()), "--out", str(out)])
    assert "wrote" in capsys.readouterr().out
    net = MRDescNet()
    net.load_state_dict(load_weights(out, keys=("model",))["model"])
    with pytest.raises(SystemExit):
        main(["import-onnx", str(default_model_path()), "--out", str(out)])
    assert "--overwrite" in capsys.readouterr().err
    # a recipe's import stage is done once this file exists, as written from this model
    stage = Stage(("import-onnx", str(default_model_path()), "--out", str(out)), (str(out),))
    assert stage_complete(stage, tmp_path, tmp_path)
    calibrated = Stage((*stage.command, "--calibration", str(tmp_path)), stage.outputs)
    assert not stage_complete(calibrated, tmp_path, tmp_path)


def test_a_unit_length_triplet_model_is_rebuilt_with_its_normalisation_and_loss(tmp_path):
    from train.export import export, model_metadata
    from train.model import Architecture

    torch.manual_seed(0)
    spec = Architecture(unit_length=True)
    model = MRDescNet(spec)
    patches = real_patches(9.0, 256, 3.0)
    with torch.no_grad():  # batch norms with real statistics, which the import must rebuild
        model.train()(torch.from_numpy(patches[:, None]))
    ckpt = {"config": {"architecture": spec.to_dict(), "loss": "triplet"}, "support": 9.0, "max_anisotropy": 3.0}
    path = tmp_path / "unit.onnx"
    export(model.eval(), path, model_metadata(ckpt, model))
    net = network_from_onnx(path, patches)
    reference = DescriptorSession(path, num_threads=1).run(patches[:16])
    with torch.no_grad():
        ours = net.eval()(torch.from_numpy(patches[:16, None])).numpy()
    assert net.spec.unit_length and np.abs(ours - reference).max() < 1e-4
    main(["import-onnx", str(path), "--out", str(tmp_path / "unit.pt")])
    imported = load_weights(tmp_path / "unit.pt", keys=("config", "support", "max_anisotropy"))
    assert imported["config"]["loss"] == "triplet" and imported["config"]["architecture"]["unit_length"] is True
    # a re-export keeps the patch geometry the model was trained on
    again = model_metadata(imported, net)
    assert (again["support"], again["max_anisotropy"]) == (9.0, 3.0)
