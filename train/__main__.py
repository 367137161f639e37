"""The development command: ``python -m train COMMAND ...``.

- ``scene sfm|photos``: build a PS scene by structure from motion, or from warped photographs;
- ``recut``: cut a multi-view scene's patches again with another patch geometry;
- ``train``: train MRDescNet on PS scenes (one option per :class:`train.training.TrainConfig` field);
- ``refiner``: train the keypoint geometry refiner on warped photos and export it (:mod:`train.refiner`);
- ``export``: ONNX models (fp32, fp16, int8) of a checkpoint, parity-checked;
- ``import-onnx``: the reverse, a checkpoint to fine-tune from an exported model (its batch norms rebuilt);
- ``soup``: the uniform average of checkpoints of one network (:mod:`train.soup`);
- ``evaluate homography|photos|pairs|reconstruct``: matching score (sequences, warped held-out photos), FPR95,
  COLMAP reconstruction;
- ``bench``: benchmarks/bench_compute.py's throughput and memory figures (from the repository root);
- ``recipe NAME``: rebuild a shipped model end to end (:mod:`train.recipes`), resuming where it stopped.

``python -m train COMMAND --help`` gives each command's options; the flags several commands share are
declared once in :mod:`train.cli`.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

from cvmrdesc.patches import SHAPE_ITERATIONS
from train import cli, export, onnx_import, recipes, refiner, soup, training
from train.checkpoint import file_sha256, load_weights
from train.data import recut, sfm, single_image
from train.evaluate import homography, pairs, photos, reconstruct


def _command(subparsers, name: str, module, help: str, parents: list) -> None:
    """A subcommand whose options are ``module.add_arguments``' and the ``parents``'; runs ``module.run_command``."""
    doc = module.__doc__
    p = subparsers.add_parser(
        name, help=help, description=doc, parents=parents, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    module.add_arguments(p)
    p.set_defaults(run=module.run_command, parser=p)


def _bench(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Forward the arguments to benchmarks/bench_compute.py's ``main`` (which reads ``sys.argv``)."""
    try:
        from benchmarks import bench_compute
    except ImportError:
        p.error("bench runs benchmarks/bench_compute.py: run it from the repository root")
    sys.argv = ["python -m train bench", *args.arguments]
    bench_compute.main()


def stage_complete(stage: recipes.Stage, data: str | Path, work: str | Path) -> bool:
    """Every output exists and records that it was made by this stage as written now (a scene's build
    options, a run's training config, the models' recipe and checkpoint, an imported checkpoint its model
    and calibration); outputs that cannot be read count as not made."""
    outputs = [Path(out.format(data=data, work=work)) for out in stage.outputs]
    if not all(path.is_file() for path in outputs):
        return False
    args = parser().parse_args(stage.argv(data, work))
    try:
        if stage.command[0] == "train":
            return _trained_as(args, outputs[0])
        if stage.command[0] == "export":
            return _exported_as(args, outputs)
        if stage.command[0] == "refiner":
            return _refiner_made_as(args, outputs[0])
        if stage.command[0] == "import-onnx":
            return _imported_as(args, outputs[0])
        if stage.command[0] == "soup":
            return _souped_as(args, outputs[0])
        return _built_as(stage.command[:2], args, outputs[0])
    except (OSError, ValueError, KeyError, TypeError):  # unreadable or foreign records
        return False


def _same_path(recorded: object, given: str | Path) -> bool:
    return isinstance(recorded, str) and Path(recorded).resolve() == Path(given).resolve()


def _built_as(command: tuple[str, ...], args, scene_json: Path) -> bool:
    """The ``scene.json`` records the build options of ``args`` (the ones that change the scene)."""
    recorded = json.loads(scene_json.read_text())
    want = {"max_anisotropy": args.max_anisotropy}
    if args.support is not None:  # recut without --support keeps the scene's
        want["support"] = args.support
    recorded.setdefault("shape_iterations", SHAPE_ITERATIONS)  # scenes cut before the option had 3
    want["shape_iterations"] = getattr(args, "shape_iterations", SHAPE_ITERATIONS)  # scene sfm has none
    if command[0] == "recut":
        return _same_path(recorded.get("recut_from"), args.scene) and all(recorded.get(k) == v for k, v in want.items())
    if command[1] == "sfm":
        images = Path(args.images) / "images" if (Path(args.images) / "images").is_dir() else Path(args.images)
        source = images
        want |= {"num_keypoints": args.keypoints, "max_points": args.max_points, "max_track": args.max_track}
        want["matching"] = "exhaustive" if args.overlap is None else f"sequential {args.overlap}"
    else:
        source = Path(args.photos)
        want |= {"views": args.views, "max_side": args.max_side, "max_pairs": args.max_pairs}
        want |= {"perspective": args.perspective, "max_tilt": args.max_tilt, "holdout_every": args.holdout_every}
    want["seed"] = args.seed
    return _same_path(recorded.get("source"), source) and all(recorded.get(k) == v for k, v in want.items())


def _trained_as(args, result_json: Path) -> bool:
    """The ``result.json`` records the training config ``args`` describe (every field, paths resolved)."""
    recorded = json.loads(result_json.read_text()).get("config")
    config = cli.dataclass_from_arguments(training.TrainConfig, args)
    return isinstance(recorded, dict) and not training.differing_fields(recorded, config, ignore=())


def _exported_as(args, models: list[Path]) -> bool:
    """Every model records the recipe ``args`` name, the SHA-256 of the checkpoint as it is now, the shape
    iterations ``args`` ask for (else the training run's) and the support (where given)."""
    if not Path(args.checkpoint).is_file():
        return False
    digest = file_sha256(args.checkpoint)
    trained_at = export.training_geometry(load_weights(args.checkpoint, keys=("config",)))["shape_iterations"]
    iterations = args.shape_iterations or trained_at
    for path in models:
        metadata = export.read_metadata(path)
        if metadata.get("recipe") != args.recipe or metadata.get("checkpoint_sha256") != digest:
            return False
        if metadata.get("shape_iterations", SHAPE_ITERATIONS) != iterations:
            return False
        if args.support is not None and metadata.get("support") != args.support:
            return False
    return True


def _imported_as(args, checkpoint: Path) -> bool:
    """The checkpoint records the SHA-256 of the model ``args`` import as it is now, and their calibration scene."""
    recorded = load_weights(checkpoint, keys=("source_sha256", "calibration"))
    if not Path(args.model).is_file() or recorded["source_sha256"] != file_sha256(args.model):
        return False
    if recorded["calibration"] is None or args.calibration is None:  # None: the scikit-image photo
        return recorded["calibration"] is None and args.calibration is None
    return _same_path(recorded["calibration"], args.calibration)


def _souped_as(args, checkpoint: Path) -> bool:
    """The soup records the SHA-256 of each checkpoint ``args`` average, as they are now, in their order."""
    recorded = [source["sha256"] for source in load_weights(checkpoint, keys=("soup",))["soup"]]
    paths = [Path(path) for path in args.checkpoints]
    return all(path.is_file() for path in paths) and recorded == [file_sha256(path) for path in paths]


def _refiner_made_as(args, model: Path) -> bool:
    """The refiner records the training options and ``--init`` checkpoint ``args`` give, and their recipe."""
    if args.init and not Path(args.init).is_file():
        return False
    metadata = export.read_metadata(model)
    recorded = refiner.recorded_conf(metadata["training"])
    return recorded == refiner.training_conf(args) and metadata.get("recipe") == args.recipe


def run_recipe(args: argparse.Namespace, p: argparse.ArgumentParser) -> None:
    """Run (or, with ``--dry-run``, print) the stages of a recipe, skipping those whose outputs are complete
    (judged when the stage comes: an earlier stage run again can make a later one stale). Before the
    first stage runs, every ``{data}`` input of the stages from the first incomplete one on must exist."""
    recipe = recipes.RECIPES[args.name]
    if not args.dry_run and (args.data is None or args.work is None):
        p.error("--data and --work are needed to run a recipe (--dry-run prints it without)")
    data, work = args.data or "{data}", args.work or "{work}"
    if not args.dry_run:
        first = next((i for i, stage in enumerate(recipe.stages) if not stage_complete(stage, data, work)), None)
        rest = recipe.stages[first:] if first is not None else ()
        missing = sorted({str(path) for stage in rest for path in stage.data_paths(data, work) if not path.exists()})
        if missing:
            p.error(f"--data {data}: the stages still to run read {', '.join(missing)}, which do not exist")
    print(f"# {recipe.name}: {recipe.summary}")
    for number, stage in enumerate(recipe.stages, start=1):
        argv, done = stage.argv(data, work), stage_complete(stage, data, work)
        print(f"[{number}/{len(recipe.stages)}] {'done' if done else 'todo'}: python -m train {shlex.join(argv)}")
        if not (done or args.dry_run):
            main(argv)


def parser() -> argparse.ArgumentParser:
    """The ``python -m train`` parser, every command and its options."""
    p = argparse.ArgumentParser(
        prog="python -m train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = p.add_subparsers(title="commands", required=True, metavar="COMMAND")
    scene = commands.add_parser("scene", help="build a PS scene (sfm: multi-view by SfM; photos: warped photos)")
    builders = scene.add_subparsers(title="builders", required=True, metavar="BUILDER")
    build = [cli.support(9.0), cli.max_anisotropy(1.0), cli.seed(), cli.overwrite()]
    _command(builders, "sfm", sfm, "multi-view scene by structure from motion (pycolmap)", build)
    photo_build = [*build, cli.shape_iterations(SHAPE_ITERATIONS)]  # multi-view scenes: recut them
    _command(builders, "photos", single_image, "single-image scene of warped photographs", photo_build)
    geometry = [
        cli.support(None, "the scene's"),
        cli.max_anisotropy(1.0),
        cli.shape_iterations(SHAPE_ITERATIONS),
        cli.overwrite(),
    ]
    _command(commands, "recut", recut, "cut a multi-view scene's patches again (no SfM)", geometry)
    _command(commands, "train", training, "train MRDescNet on PS scenes", [cli.overwrite()])
    refining = [
        cli.seed(7),
        cli.shape_iterations(
            SHAPE_ITERATIONS, what="Baumberg iterations of the affine shapes it trains on and reads, its descriptor's"
        ),
        cli.overwrite(),
    ]
    _command(commands, "refiner", refiner, "train the keypoint geometry refiner on warped photos", refining)
    _command(
        commands,
        "export",
        export,
        "ONNX models of a checkpoint",
        [
            cli.support(None, "the training one"),
            cli.shape_iterations(None, "the training run's", "Baumberg iterations of the shape estimate at inference"),
            cli.overwrite(),
        ],
    )
    _command(commands, "import-onnx", onnx_import, "a trainable checkpoint of an exported model", [cli.overwrite()])
    _command(commands, "soup", soup, "the uniform average of checkpoints of one network", [cli.overwrite()])
    evaluate = commands.add_parser("evaluate", help="evaluate descriptors (homography, photos, pairs, reconstruct)")
    tasks = evaluate.add_subparsers(title="tasks", required=True, metavar="TASK")
    describing = [cli.describers(), cli.support(), cli.max_anisotropy(), cli.shape_iterations(), cli.overwrite()]
    _command(tasks, "homography", homography, "matching score on homography sequences", describing)
    _command(
        tasks,
        "photos",
        photos,
        "matching score on warped held-out photos (training's validation)",
        [*describing, cli.seed()],
    )
    patch_describers = [cli.describers(refiner=False), cli.overwrite()]  # fixed patches: no keypoint to refine
    _command(tasks, "pairs", pairs, "FPR95 and ROC on labelled patch pairs", patch_describers)
    _command(tasks, "reconstruct", reconstruct, "COLMAP reconstruction of Strecha-layout scenes", describing)
    bench = commands.add_parser(
        "bench", help="compute() throughput and memory (benchmarks/bench_compute.py)", add_help=False
    )
    bench.add_argument("arguments", nargs=argparse.REMAINDER, help="bench_compute.py's arguments (--help for them)")
    bench.set_defaults(run=_bench, parser=bench)
    recipe = commands.add_parser(
        "recipe",
        help="rebuild a shipped model end to end",
        description=recipes.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    recipe.add_argument("name", choices=sorted(recipes.RECIPES))
    recipe.add_argument("--data", help="the shared data root (train/multiview/*, train/photos)")
    recipe.add_argument("--work", help="folder for everything the recipe writes (scenes/, runs/, models/)")
    recipe.add_argument("--dry-run", action="store_true", help="print the stages and which are done; run nothing")
    recipe.set_defaults(run=run_recipe, parser=recipe)
    return p


def main(argv: list[str] | None = None) -> None:
    """Parse ``argv`` (default: the command line) and run its command."""
    p = parser()
    # bench's arguments, options first (--help) too, are bench_compute.py's: argparse would claim them
    args, unknown = p.parse_known_args(argv)
    if args.run is _bench:
        args.arguments = unknown + args.arguments
    elif unknown:
        p.error(f"unrecognized arguments: {' '.join(unknown)}")
    args.run(args, args.parser)


if __name__ == "__main__":
    main()
