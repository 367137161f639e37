"""The development command ``python -m train``: its commands, the training options generated from
TrainConfig, the shared flags declared once, and the recipes (dry run, resuming, the shipped chain)."""

import argparse
import dataclasses
import json
import re
from pathlib import Path

import onnx
import pytest

import cvmrdesc
from cvmrdesc.runtime import default_model_path
from tests.helpers import REPO, train_command
from train.__main__ import parser, run_recipe, stage_complete
from train.cli import add_dataclass_arguments, dataclass_from_arguments
from train.model import Architecture, MRDescNet
from train.recipes import MULTIVIEW, RECIPES, VALIDATION, Stage
from train.training import TrainConfig, check_options

COMMANDS = ("scene", "recut", "train", "export", "evaluate", "bench", "recipe", "soup")


def test_help_lists_every_command(capsys):
    with pytest.raises(SystemExit) as exit_info:
        train_command(["--help"])
    out = capsys.readouterr().out
    assert exit_info.value.code == 0 and all(re.search(rf"^\s+{c}\s", out, re.M) for c in COMMANDS)


def test_every_train_config_field_can_be_set_from_the_command_line():
    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, TrainConfig)
    argv = ["--out", "o", "--scenes", "a", "b", "--val-scene", "v", "--val-photos", "p", "--sampling", "mined"]
    argv += ["--select", "matching-score", "--minutes", "2.5", "--bank-channels", "8", "16", "32"]
    argv += ["--pool-after", "2", "3", "--head-channels", "64", "32", "--head-kernels", "3", "3", "--lr", "0.5"]
    argv += ["--weight-decay", "0.25", "--epoch-batches", "7", "--pool", "9", "--in-batch-pairs", "11"]
    argv += ["--multiview-share", "0.75", "--holdout-every", "13", "--max-side", "320", "--val-pairs", "3"]
    argv += ["--val-test-pairs", "17", "--val-keypoints", "19", "--checkpoint-minutes", "0.5", "--log-every", "5"]
    argv += ["--threads", "2", "--device", "cpu", "--bf16", "--seed", "23", "--max-steps", "29", "--init", "i.pt"]
    argv += ["--loss", "triplet", "--unit-length", "--init-partial", "--sos-weight", "0.5", "--hybrid-alpha", "3"]
    argv += ["--teacher", "t.onnx", "--distill-weight", "2", "--shape-iterations", "1", "--other-cuts", "a-sq"]
    config = dataclass_from_arguments(TrainConfig, p.parse_args(argv))
    defaults = TrainConfig(out="x", scenes=["y"])
    # every field differs from its default: none is left out of the command line, none restated
    changed = {f.name for f in dataclasses.fields(TrainConfig) if getattr(config, f.name) != getattr(defaults, f.name)}
    assert changed == {f.name for f in dataclasses.fields(TrainConfig)}
    assert config.architecture == Architecture((8, 16, 32), (2, 3), (64, 32), (3, 3), unit_length=True)
    assert config.scenes == ["a", "b"] and config.max_steps == 29 and config.lr == 0.5 and config.sos_weight == 0.5
    assert config.hybrid_alpha == 3.0
    assert config.teacher == "t.onnx" and config.distill_weight == 2.0 and config.shape_iterations == 1
    assert config.other_cuts == ["a-sq"] and config.bf16 is True


@dataclasses.dataclass
class Toy:
    flag: bool = True
    sizes: tuple[int, ...] = (1, 2)
    pair: tuple[int, int] | None = None
    mode: str = dataclasses.field(default="a", metadata={"help": "how", "choices": ("a", "b")})
    limit: int | None = dataclasses.field(default=None, metadata={"help": "at most (default: no limit)"})


def toy(argv: list[str]) -> tuple[Toy, argparse.ArgumentParser]:
    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, Toy)
    return dataclass_from_arguments(Toy, p.parse_args(argv)), p


def test_generated_bool_options_are_flags_with_a_negation():
    assert toy([])[0].flag is True and toy(["--no-flag"])[0].flag is False and toy(["--flag"])[0].flag is True
    with pytest.raises(SystemExit):  # not "--flag False", which type=bool read as True
        toy(["--flag", "False"])


def test_generated_variadic_tuples_take_any_count_and_optional_tuples_come_back_as_tuples():
    assert toy(["--sizes", "3"])[0].sizes == (3,) and toy(["--sizes", "3", "4", "5"])[0].sizes == (3, 4, 5)
    assert toy(["--pair", "6", "7"])[0].pair == (6, 7) and toy([])[0].pair is None


def test_generated_options_refuse_annotations_they_cannot_parse():
    @dataclasses.dataclass
    class Bad:
        table: dict[str, int] = dataclasses.field(default_factory=dict)

    with pytest.raises(TypeError, match="'table'"):
        add_dataclass_arguments(argparse.ArgumentParser(), Bad)


def test_generated_help_shows_choices_architecture_help_and_one_default():
    text = " ".join(toy([])[1].format_help().split())
    assert "how (one of: a, b) (default: a)" in text and "at most (default: no limit)" in text
    assert "(default: no limit) (default" not in text
    p = argparse.ArgumentParser()
    add_dataclass_arguments(p, TrainConfig)
    text = " ".join(p.format_help().split())
    assert "(one of: hardest, mined)" in text and "(one of: fpr95, matching-score)" in text
    assert "--bank-channels BANK_CHANNELS BANK_CHANNELS BANK_CHANNELS output channels" in text
    assert "(default: the budget only) (default" not in text


def test_train_defaults_are_the_shipped_models():
    assert TrainConfig(out="x", scenes=["y"]).sampling == "hardest"
    shipped = onnx.load(str(default_model_path()))
    metadata = {p.key.removeprefix("cvmrdesc."): json.loads(p.value) for p in shipped.metadata_props}
    assert MRDescNet().architecture() == TrainConfig(out="x", scenes=["y"]).architecture.to_dict()
    recipe = RECIPES[f"mrdesc-{cvmrdesc.__version__}"]  # the shipped version has its recipe
    assert recipe.version == metadata["version"] == cvmrdesc.__version__
    last = recipe.last_training.command
    # the default network, with unit-length output where the recipe's loss asks for it
    unit_length = "--unit-length" in last
    assert Architecture(**metadata["architecture"]) == dataclasses.replace(MRDescNet().spec, unit_length=unit_length)
    # the recipe's last training stage trains on the scenes, and validates on the one, the model records
    scenes = last[last.index("--scenes") + 1 : last.index("--val-scene")]
    assert [s.rpartition("/")[2] for s in scenes] == metadata["training_scenes"]
    assert last[last.index("--val-scene") + 1].rpartition("/")[2] == metadata["validation_scene"]


def test_shared_flags_are_declared_once():
    source = "\n".join(p.read_text() for p in (REPO / "train").rglob("*.py"))
    for flag in ("--support", "--max-anisotropy", "--weights-dir", "--model", "--overwrite", "--seed"):
        assert len(re.findall(rf'add_argument\(\s*"{flag}"', source)) == 1, flag


def test_every_stage_of_every_recipe_parses_and_its_training_options_are_accepted():
    p = parser()
    for recipe in RECIPES.values():
        for stage in recipe.stages:
            args = p.parse_args(stage.argv("/data", "/work"))  # a stage the command does not know fails here
            if stage.command[0] == "train":
                check_options(dataclass_from_arguments(TrainConfig, args))  # no combination training refuses


def recipe_args(name: str, tmp_path, dry_run: bool = False) -> argparse.Namespace:
    return argparse.Namespace(name=name, data=str(tmp_path / "data"), work=str(tmp_path / "work"), dry_run=dry_run)


def test_recipe_dry_run_prints_the_chain_and_runs_nothing(tmp_path, capsys, monkeypatch):
    import train.__main__ as module

    p = parser()
    args = p.parse_args(["recipe", "mrdesc-0.4.0", "--dry-run"])
    monkeypatch.setattr(module, "main", lambda argv: pytest.fail(f"ran {argv}"))
    args.run(args, args.parser)
    lines = capsys.readouterr().out.splitlines()
    stages = RECIPES["mrdesc-0.4.0"].stages
    assert len(lines) == 1 + len(stages) and all("todo: python -m train" in line for line in lines[1:])
    assert "{data}/train/multiview/castle-P30" in lines[1] and lines[-1].endswith("--recipe mrdesc-0.4.0")


def data_root(tmp_path, photos: bool = True):
    """The data folders a recipe reads (empty: the stages are not run)."""
    data = tmp_path / "data"
    for name in (*MULTIVIEW, VALIDATION):
        (data / "train" / "multiview" / name).mkdir(parents=True)
    if photos:
        (data / "train" / "photos").mkdir(parents=True)
    return data


def built_scene_json(stage, data, work, **change) -> None:
    """The scene.json the sfm builder writes for ``stage`` (its options), with ``change`` applied."""
    args = parser().parse_args(stage.argv(data, work))
    info = {"kind": "multi-view", "support": args.support, "max_anisotropy": args.max_anisotropy}
    info |= {"source": args.images, "num_keypoints": args.keypoints, "matching": "exhaustive"}
    info |= {"max_points": args.max_points, "max_track": args.max_track, "seed": args.seed, "num_patches": 5}
    out = Path(stage.outputs[0].format(data=data, work=work))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**info, **change}))


def test_recipe_skips_only_stages_whose_outputs_record_the_stage(tmp_path, capsys, monkeypatch):
    import train.__main__ as module

    ran = []
    monkeypatch.setattr(module, "main", ran.append)
    recipe = RECIPES["mrdesc-0.2.0"]
    args = recipe_args("mrdesc-0.2.0", tmp_path)
    data_root(tmp_path)
    for stage in recipe.stages[:3]:  # three scenes built before the chain stopped
        built_scene_json(stage, args.data, args.work)
    built_scene_json(recipe.stages[3], args.data, args.work, seed=1)  # built with another seed: not this stage
    built_scene_json(recipe.stages[4], args.data, args.work, max_anisotropy=3.0)
    built_scene_json(recipe.stages[5], args.data, args.work, source=str(tmp_path / "elsewhere"))
    train_stage = recipe.last_training
    result = Path(train_stage.outputs[0].format(data=args.data, work=args.work))
    result.parent.mkdir(parents=True)
    config = dataclass_from_arguments(TrainConfig, parser().parse_args(train_stage.argv(args.data, args.work)))
    result.write_text(json.dumps({"step": 3, "config": dataclasses.asdict(dataclasses.replace(config, max_steps=3))}))
    run_recipe(args, parser())
    assert ran == [s.argv(args.data, args.work) for s in recipe.stages[3:]]
    out = capsys.readouterr().out
    assert out.count("done:") == 3 and out.count("todo:") == len(recipe.stages) - 3
    result.write_text(json.dumps({"step": 3000, "config": dataclasses.asdict(config)}))  # the stage's own run
    assert stage_complete(train_stage, args.data, args.work)


def test_a_recut_stage_is_complete_only_at_its_shape_iterations(tmp_path):
    stage = next(s for s in RECIPES["mrdesc-0.4.0"].stages if s.command[0] == "recut")  # 3, the default
    data, work = tmp_path / "data", tmp_path / "work"
    args = parser().parse_args(stage.argv(data, work))
    out = Path(stage.outputs[0].format(data=data, work=work))
    out.parent.mkdir(parents=True)
    recorded = {"kind": "multi-view", "support": 9.0, "max_anisotropy": 3.0, "recut_from": args.scene}
    out.write_text(json.dumps(recorded))  # recut before the option existed: 3 iterations
    assert stage_complete(stage, data, work)
    out.write_text(json.dumps({**recorded, "shape_iterations": 1}))
    assert not stage_complete(stage, data, work)
    one = Stage((*stage.command, "--shape-iterations", "1"), stage.outputs)
    assert stage_complete(one, data, work)


def _save_identity_model(path: Path) -> None:
    """A one-node ONNX model, to carry the metadata of a stage's export."""
    from onnx import TensorProto, helper

    x, y = (helper.make_tensor_value_info(name, TensorProto.FLOAT, [1]) for name in "xy")
    onnx.save(
        helper.make_model(helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "g", [x], [y])), str(path)
    )


def _write_stage_input(stage: Stage, option: str, data: Path, work: Path, content: bytes) -> Path:
    """Write the file that ``option`` of ``stage`` names (a checkpoint it reads)."""
    path = Path(stage.argv(data, work)[stage.command.index(option) + 1])
    path.parent.mkdir(parents=True)
    path.write_bytes(content)
    return path


def _checkpoint_bytes(config: dict, tmp_path: Path) -> bytes:
    """A torch file holding ``{"config": config}``, as the stage's checkpoint."""
    import torch

    torch.save({"config": config}, tmp_path / "ckpt.pt")
    return (tmp_path / "ckpt.pt").read_bytes()


def test_recipe_export_stage_is_done_only_for_the_current_checkpoint(tmp_path):
    from train.checkpoint import file_sha256
    from train.export import _write_metadata

    stage = RECIPES["mrdesc-0.2.0"].stages[-1]
    data, work = tmp_path / "data", tmp_path / "work"
    checkpoint = _write_stage_input(stage, "--checkpoint", data, work, _checkpoint_bytes({"loss": "a"}, tmp_path))
    models = [Path(out.format(data=data, work=work)) for out in stage.outputs]
    models[0].parent.mkdir(parents=True)

    def write(recipe: str, digest: str, **metadata) -> None:
        for path in models:
            _save_identity_model(path)
            _write_metadata(path, {"recipe": recipe, "checkpoint_sha256": digest, **metadata})

    write("mrdesc-0.2.0", file_sha256(checkpoint))
    assert stage_complete(stage, data, work)
    write("mrdesc-0.3.0", file_sha256(checkpoint))  # another recipe's models
    assert not stage_complete(stage, data, work)
    write("mrdesc-0.2.0", file_sha256(checkpoint))
    checkpoint.write_bytes(_checkpoint_bytes({"loss": "b"}, tmp_path))  # exported from an earlier best.pt
    assert not stage_complete(stage, data, work)
    write("mrdesc-0.2.0", file_sha256(checkpoint))
    with_support = Stage((*stage.command, "--support", "7"), stage.outputs)
    assert not stage_complete(with_support, data, work)  # the models keep the training support
    write("mrdesc-0.2.0", file_sha256(checkpoint), support=7.0)
    assert stage_complete(with_support, data, work)


def test_recipe_stops_on_a_missing_data_folder_before_the_first_stage(tmp_path, capsys, monkeypatch):
    import train.__main__ as module

    monkeypatch.setattr(module, "main", lambda argv: pytest.fail(f"ran {argv}"))
    data_root(tmp_path, photos=False)
    with pytest.raises(SystemExit) as exit_info:
        run_recipe(recipe_args("mrdesc-0.4.0", tmp_path), parser())
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and str(tmp_path / "data" / "train" / "photos") in err
    assert "castle-P30" not in err  # the folders that exist are not named


def test_recipe_needs_data_and_work_to_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        train_command(["recipe", "mrdesc-0.4.0", "--work", str(tmp_path)])
    assert exit_info.value.code == 2 and "--data" in capsys.readouterr().err


def test_an_export_stage_without_shape_iterations_wants_the_training_runs(tmp_path):
    from train.checkpoint import file_sha256
    from train.export import _write_metadata

    stage = RECIPES["mrdesc-0.5.0"].stages[-1]  # no --shape-iterations; here its run trained at 1
    data, work = tmp_path / "data", tmp_path / "work"
    checkpoint = _write_stage_input(
        stage, "--checkpoint", data, work, _checkpoint_bytes({"shape_iterations": 1}, tmp_path)
    )
    models = [Path(out.format(data=data, work=work)) for out in stage.outputs]
    models[0].parent.mkdir(parents=True)
    for iterations, complete in ((3, False), (1, True)):
        for path in models:
            _save_identity_model(path)
            metadata = {"recipe": "mrdesc-0.5.0", "checkpoint_sha256": file_sha256(checkpoint)}
            _write_metadata(path, {**metadata, "shape_iterations": iterations})
        assert stage_complete(stage, data, work) is complete


def test_last_stage_outputs_are_the_files_its_command_writes():
    from pathlib import Path

    from cvmrdesc.refiner import REFINER_FILE
    from train.export import sibling_paths

    for recipe in RECIPES.values():
        stage = recipe.stages[-1]
        out = Path(stage.argv("d", "w")[stage.command.index("--out") + 1])
        written = [out / REFINER_FILE] if stage.command[0] == "refiner" else sibling_paths(out).values()
        assert [str(p) for p in written] == [o.format(data="d", work="w") for o in stage.outputs]


def test_bench_forwards_every_argument_to_bench_compute(monkeypatch):
    import sys

    from benchmarks import bench_compute

    seen = []
    monkeypatch.setattr(bench_compute, "main", lambda: seen.append(list(sys.argv[1:])))
    monkeypatch.setattr(sys, "argv", list(sys.argv))
    train_command(["bench", "--help"])
    train_command(["bench", "img.png", "--keypoints", "2000", "--sweep"])
    assert seen == [["--help"], ["img.png", "--keypoints", "2000", "--sweep"]]


@pytest.mark.slow
def test_a_photo_scene_built_by_its_stage_is_complete_and_one_of_other_options_is_not(tmp_path):
    import cv2
    from skimage import data as images

    stages = RECIPES["mrdesc-0.4.0"].stages  # photos-tilt-aa3: --max-tilt 2.5 --max-anisotropy 3
    stage = next(s for s in stages if s.command[:2] == ("scene", "photos") and "--max-anisotropy" in s.command)
    photos = tmp_path / "data" / "train" / "photos"
    photos.mkdir(parents=True)
    for name in ("astronaut", "coffee", "chelsea"):
        cv2.imwrite(str(photos / f"{name}.png"), cv2.resize(getattr(images, name)(), (320, 240)))
    data, work = tmp_path / "data", tmp_path / "work"
    argv = stage.argv(data, work)
    train_command([*argv[: argv.index("--processes")], "--holdout-every", "3"])  # one process; another hold-out
    assert not stage_complete(stage, data, work)
    train_command([*argv[: argv.index("--processes")], "--overwrite"])  # as the stage says (processes aside)
    assert stage_complete(stage, data, work)


def test_recipe_import_stage_is_done_only_for_the_model_and_calibration_it_names(tmp_path):
    import torch

    from train.checkpoint import file_sha256

    stage = next(s for s in RECIPES["mrdesc-0.5.2"].stages if s.command[0] == "import-onnx")
    data, work = tmp_path / "data", tmp_path / "work"
    model = _write_stage_input(stage, "import-onnx", data, work, b"an exported model")  # its one positional
    calibration = Path(stage.argv(data, work)[stage.command.index("--calibration") + 1])
    checkpoint = Path(stage.outputs[0].format(data=data, work=work))
    checkpoint.parent.mkdir(parents=True)

    def write(scene: Path | None) -> None:
        torch.save({"source_sha256": file_sha256(model), "calibration": scene and str(scene)}, checkpoint)

    write(calibration)
    assert stage_complete(stage, data, work)
    write(tmp_path / "another-scene")
    assert not stage_complete(stage, data, work)
    write(None)  # calibrated on the scikit-image photo
    assert not stage_complete(stage, data, work)
    write(calibration)
    model.write_bytes(b"the model exported again")
    assert not stage_complete(stage, data, work)
    torch.save({"model": {}, "config": {}}, checkpoint)  # imported before checkpoints recorded their model
    assert not stage_complete(stage, data, work)


def test_recipe_refiner_stage_is_done_only_when_its_model_records_the_stage(tmp_path):
    from train.checkpoint import file_sha256
    from train.export import _write_metadata

    stage = RECIPES["geometry-refiner-1.0"].stages[-1]
    data, work = tmp_path / "data", tmp_path / "work"
    init = _write_stage_input(stage, "--init", data, work, b"weights of the first stage")
    model = Path(stage.outputs[0].format(data=data, work=work))
    model.parent.mkdir(parents=True)
    conf = {"minutes": 20.0, "augment_turn": 15.0, "augment_log_size": 0.25, "lr": 5e-4, "seed": 7}
    conf |= {"photos": "photos", "init_sha256": file_sha256(init)}

    def write(recipe: str | None, **changes) -> None:
        _save_identity_model(model)
        _write_metadata(model, {"recipe": recipe, "training": {**conf, **changes}})

    assert not stage_complete(stage, data, work)  # no model yet
    write("geometry-refiner-1.0")
    assert stage_complete(stage, data, work)
    write(None)  # the same training, exported without the recipe
    assert not stage_complete(stage, data, work)
    write("geometry-refiner-1.0", lr=1e-3)
    assert not stage_complete(stage, data, work)
    write("geometry-refiner-1.0", width=1.5)  # conf above is 1.0's record: no width, so 1 is taken
    assert not stage_complete(stage, data, work)
    write("geometry-refiner-1.0", width=1.0, pairs_per_warp=100)  # the same, recorded as runs record it now
    assert stage_complete(stage, data, work)
    write("geometry-refiner-1.0")
    init.write_bytes(b"weights of a rerun of the first stage")
    assert not stage_complete(stage, data, work)
