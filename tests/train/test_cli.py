"""The development command ``python -m train``: its commands, the training options generated from
TrainConfig, the shared flags declared once, and the recipes (dry run, resuming, the shipped chain)."""

import argparse
import dataclasses
import json
import re

import onnx
import pytest

import cvmrdesc
from cvmrdesc.runtime import default_model_path
from tests.helpers import REPO, train_command
from train.__main__ import parser, run_recipe
from train.cli import add_dataclass_arguments, dataclass_from_arguments
from train.model import Architecture, MRDescNet
from train.recipes import RECIPES
from train.training import TrainConfig

COMMANDS = ("scene", "recut", "train", "export", "evaluate", "bench", "recipe")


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
    argv += ["--threads", "2", "--device", "cpu", "--seed", "23", "--max-steps", "29", "--init", "i.pt"]
    config = dataclass_from_arguments(TrainConfig, p.parse_args(argv))
    defaults = TrainConfig(out="x", scenes=["y"])
    # every field differs from its default: none is left out of the command line, none restated
    changed = {f.name for f in dataclasses.fields(TrainConfig) if getattr(config, f.name) != getattr(defaults, f.name)}
    assert changed == {f.name for f in dataclasses.fields(TrainConfig)}
    assert config.architecture == Architecture((8, 16, 32), (2, 3), (64, 32), (3, 3))
    assert config.scenes == ["a", "b"] and config.max_steps == 29 and config.lr == 0.5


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
    assert MRDescNet().architecture() == metadata["architecture"]
    recipe = RECIPES[f"mrdesc-{cvmrdesc.__version__}"]  # the shipped version has its recipe
    assert recipe.version == metadata["version"] == cvmrdesc.__version__
    # the recipe's last training stage trains on the scenes, and validates on the one, the model records
    last = [s for s in recipe.stages if s.command[0] == "train"][-1].command
    scenes = last[last.index("--scenes") + 1 : last.index("--val-scene")]
    assert [s.rpartition("/")[2] for s in scenes] == metadata["training_scenes"]
    assert last[last.index("--val-scene") + 1].rpartition("/")[2] == metadata["validation_scene"]


def test_shared_flags_are_declared_once():
    source = "\n".join(p.read_text() for p in (REPO / "train").rglob("*.py"))
    for flag in ("--support", "--max-anisotropy", "--weights-dir", "--model", "--overwrite", "--seed"):
        assert len(re.findall(rf'add_argument\(\s*"{flag}"', source)) == 1, flag


def test_every_stage_of_every_recipe_parses():
    p = parser()
    for recipe in RECIPES.values():
        for stage in recipe.stages:
            p.parse_args(stage.argv("/data", "/work"))  # a stage the command does not know fails here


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


def test_recipe_skips_complete_stages_and_runs_the_rest_in_order(tmp_path, capsys, monkeypatch):
    import train.__main__ as module

    ran = []
    monkeypatch.setattr(module, "main", ran.append)
    recipe = RECIPES["mrdesc-0.2.0"]
    args = recipe_args("mrdesc-0.2.0", tmp_path)
    for stage in recipe.stages[:3]:  # three scenes built before the chain stopped
        for out in stage.outputs:
            path = tmp_path / out.format(data=tmp_path / "data", work=tmp_path / "work")
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text("{}")
    run_recipe(args, parser())
    assert ran == [s.argv(args.data, args.work) for s in recipe.stages[3:]]
    out = capsys.readouterr().out
    assert out.count("done:") == 3 and out.count("todo:") == len(recipe.stages) - 3


def test_recipe_needs_data_and_work_to_run(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        train_command(["recipe", "mrdesc-0.4.0", "--work", str(tmp_path)])
    assert exit_info.value.code == 2 and "--data" in capsys.readouterr().err


def test_export_stage_outputs_are_the_files_export_writes():
    from pathlib import Path

    from train.export import sibling_paths

    for recipe in RECIPES.values():
        stage = recipe.stages[-1]
        out = Path(stage.argv("d", "w")[stage.command.index("--out") + 1])
        assert [str(p) for p in sibling_paths(out).values()] == [o.format(data="d", work="w") for o in stage.outputs]


def test_bench_forwards_every_argument_to_bench_compute(monkeypatch):
    import sys

    from benchmarks import bench_compute

    seen = []
    monkeypatch.setattr(bench_compute, "main", lambda: seen.append(list(sys.argv[1:])))
    monkeypatch.setattr(sys, "argv", list(sys.argv))
    train_command(["bench", "--help"])
    train_command(["bench", "img.png", "--keypoints", "2000", "--sweep"])
    assert seen == [["--help"], ["img.png", "--keypoints", "2000", "--sweep"]]
