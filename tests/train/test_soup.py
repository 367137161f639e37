"""train.soup: the mean of checkpoints, refused for other networks, recorded for export and the recipes."""

import pytest
import torch

from tests.helpers import train_command
from tests.train.test_export import training_checkpoint
from train.checkpoint import CheckpointError, file_sha256, load_weights
from train.export import load_checkpoint, model_metadata
from train.soup import soup


def two_checkpoints(tmp_path):
    """best.pt (step 3) and last.pt laid out as training saves them (its step inside ``state``), other weights."""
    training_checkpoint(tmp_path / "best.pt")
    last = load_weights(tmp_path / "best.pt")
    torch.manual_seed(1)
    last["model"] = {k: v + torch.randn_like(v) if v.is_floating_point() else v + 5 for k, v in last["model"].items()}
    state = {"step": 9, "epoch": 2}
    kept = {k: last[k] for k in ("model", "config", "support", "max_anisotropy")}
    torch.save(kept | {"state": state}, tmp_path / "last.pt")
    return tmp_path / "best.pt", tmp_path / "last.pt"


def test_soup_is_the_mean_of_the_floats_and_keeps_the_first_counters(tmp_path):
    best, last = two_checkpoints(tmp_path)
    a, b = load_weights(best)["model"], load_weights(last)["model"]
    averaged = soup([best, last])
    for name, tensor in averaged["model"].items():
        if tensor.is_floating_point():
            torch.testing.assert_close(tensor, (a[name] + b[name]) / 2)
        else:  # num_batches_tracked: not a weight
            assert torch.equal(tensor, a[name]) and not torch.equal(tensor, b[name])
    assert [s["step"] for s in averaged["soup"]] == [3, 9] and averaged["step"] == 9
    assert averaged["soup"][1]["sha256"] == file_sha256(last) and averaged["support"] == 9.0


def test_soup_cli_writes_an_exportable_checkpoint_and_refuses_to_overwrite(tmp_path, capsys):
    best, last = two_checkpoints(tmp_path)
    out = tmp_path / "soup.pt"
    train_command(["soup", str(best), str(last), "--out", str(out)])
    assert "wrote" in capsys.readouterr().out
    model, ckpt = load_checkpoint(out)
    metadata = model_metadata(ckpt, model)
    assert metadata["averaged_steps"] == [3, 9] and metadata["training_steps"] == 9
    assert metadata["validation_matching_score"] is None  # the mix was never validated in training
    before = out.read_bytes()
    with pytest.raises(SystemExit):
        train_command(["soup", str(best), str(last), "--out", str(out)])
    assert "exists" in capsys.readouterr().err and out.read_bytes() == before
    with pytest.raises(SystemExit):  # an input is never the output
        train_command(["soup", str(best), str(last), "--out", str(best), "--overwrite"])
    assert load_weights(best)["step"] == 3


def test_soup_refuses_one_input_other_networks_and_other_patches(tmp_path):
    best, last = two_checkpoints(tmp_path)
    with pytest.raises(CheckpointError, match="two checkpoints"):
        soup([best])
    wide = load_weights(last)
    wide["model"] = dict(wide["model"], **{"fc.weight": torch.zeros(64, 4096)})
    torch.save(wide, tmp_path / "wide.pt")
    with pytest.raises(CheckpointError, match=r"wide.pt: another set of tensors"):
        soup([best, tmp_path / "wide.pt"])
    plain = load_weights(last)
    plain["config"] = plain["config"] | {"architecture": {**plain["config"]["architecture"], "unit_length": True}}
    torch.save(plain, tmp_path / "plain.pt")  # the same tensors, another network's output
    with pytest.raises(CheckpointError, match=r"plain.pt: another architecture than .*best.pt's"):
        soup([best, tmp_path / "plain.pt"])
    torch.save(load_weights(last) | {"max_anisotropy": 3.0}, tmp_path / "aa3.pt")
    iterated = load_weights(last)
    iterated["config"] = iterated["config"] | {"shape_iterations": iterated["config"]["shape_iterations"] + 1}
    torch.save(iterated, tmp_path / "it.pt")
    for name in ("aa3.pt", "it.pt"):
        with pytest.raises(CheckpointError, match=rf"{name}: another patch geometry"):
            soup([best, tmp_path / name])
    torch.save(load_weights(last) | {"config": "scenes/a"}, tmp_path / "flat.pt")
    with pytest.raises(CheckpointError, match="flat.pt: not a checkpoint of this kind"):
        soup([best, tmp_path / "flat.pt"])


def test_crafted_input_is_refused_and_not_run(tmp_path, capsys):
    from tests.helpers import crafted_torch_file

    best, _ = two_checkpoints(tmp_path)
    marker = tmp_path / "marker"
    crafted = crafted_torch_file(tmp_path / "crafted.pt", marker, "model", config={})
    with pytest.raises(SystemExit):
        train_command(["soup", str(best), str(crafted), "--out", str(tmp_path / "soup.pt")])
    assert "crafted.pt" in capsys.readouterr().err
    assert not marker.exists() and not (tmp_path / "soup.pt").exists()


def test_a_recipes_soup_stage_is_complete_until_an_input_changes(tmp_path):
    from train import recipes
    from train.__main__ import stage_complete

    run = tmp_path / "work" / "runs" / "r"
    run.mkdir(parents=True)
    two_checkpoints(run)
    stage = recipes.soup("r", ("best.pt", "last.pt"), "soup.pt")
    data, work = tmp_path / "data", tmp_path / "work"
    assert not stage_complete(stage, data, work)
    train_command(stage.argv(data, work))
    assert stage_complete(stage, data, work)
    torch.save(load_weights(run / "best.pt") | {"step": 4}, run / "last.pt")  # the run resumed and ended again
    assert not stage_complete(stage, data, work)
    shipped = recipes.RECIPES["mrdesc-0.5.6"].stages
    assert shipped[-2].command[0] == "soup" and shipped[-1].option("--checkpoint") == [shipped[-2].outputs[0]]


def test_export_with_a_recipe_refuses_a_soup_where_it_makes_none_and_the_reverse():
    from train.export import check_recipe
    from train.recipes import RECIPES

    souped, unsouped = RECIPES["mrdesc-0.5.6"], RECIPES["mrdesc-0.5.5"]
    config = {
        "scenes": souped.last_training.option("--scenes"),
        "val_scene": souped.last_training.option("--val-scene")[0],
        "sampling": "hardest",
    }
    trained, mean = {"config": config}, {"config": config, "soup": [{"file": "best.pt"}, {"file": "last.pt"}]}
    check_recipe(trained, unsouped)
    check_recipe(mean, souped)
    with pytest.raises(ValueError, match="mrdesc-0.5.6.*own checkpoint, not a soup"):
        check_recipe(trained, souped)
    with pytest.raises(ValueError, match="mrdesc-0.5.5.*a soup of checkpoints"):
        check_recipe(mean, unsouped)
