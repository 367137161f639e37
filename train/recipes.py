"""Each shipped model as a named chain of stages: scene builds, training runs with their inits, export.

``python -m train recipe mrdesc-0.5.0 --data DATA --work WORK`` runs the chain end to end, skipping every
stage whose output exists complete (so a stopped chain resumes where it stopped; a stopped training
stage resumes from its ``last.pt``); ``--dry-run`` prints it. ``DATA`` is the shared data root
(``train/multiview/*``, ``train/photos``); everything is written under ``WORK`` (``scenes/``, ``runs/``,
``models/NAME/``), never into the package. The ONNX metadata of the export records the recipe's name
and its stages as written here, with the placeholders ``{data}`` and ``{work}`` (no machine's paths).

The chains are those docs/MODEL.md describes (0.2.0 from scratch, 0.3.0 and 0.4.0 fine-tunes of their
predecessors, 0.5.0 from scratch again, 0.5.1 its export run at one affine shape iteration, 0.5.2 0.5.1
fine-tuned on both cuts of its keypoints, 0.5.3 0.5.2 fine-tuned with HyNet's loss, 0.5.4 0.5.3's run continued
at another alpha of that loss, 0.5.5 0.5.4's data and loss from scratch in one run, 0.5.6 the mean of that run's
best and last weights, the fast network distilled from 0.5.0, and the geometry refiner).
A rerun matches them in recipe and data, not bit for bit: 0.2.0's validation predates the tilt in
``train.training.VALIDATION_WARP`` and its run was stopped and resumed a few times; 0.5.0's run trained
its first 30.5 minutes under a 600-minute cosine budget, then resumed under this 120-minute one. 0.4.0
recuts its ``-aa3`` scenes from 0.2.0's and 0.5.0 builds them directly under the same names, so the two
chains need separate ``WORK`` folders (a build refuses an existing scene).
A stage is complete when its outputs exist and record that they were made by the stage as written now:
a scene's ``scene.json`` its build options, a run's ``result.json`` its whole training config, the
three models the recipe's name and the SHA-256 of the checkpoint they were exported from, a refiner its
training options, ``--init`` checkpoint's SHA-256 and recipe, an imported checkpoint the SHA-256 of its
model and its calibration scene.
It describes the chains; ``train.__main__`` checks and runs them.
"""

from __future__ import annotations

import shlex
from dataclasses import dataclass
from pathlib import Path

from cvmrdesc.refiner import REFINER_FILE
from cvmrdesc.runtime import MODEL_SUFFIXES

MULTIVIEW = ("castle-P30", "dino-sparse-ring", "et", "fern", "kermit", "lund", "monstree", "temple-ring")
VALIDATION = "sceaux-castle"  # held out: validation FPR95, never trained on
PHOTOS = "{data}/train/photos"


@dataclass(frozen=True)
class Stage:
    """One command of a chain.

    Attributes:
        command: the arguments of ``python -m train``, with ``{data}`` and ``{work}`` placeholders.
        outputs: files (same placeholders) that the stage writes only when it has finished (moved into
            place, or written last) and that record how they were made (:meth:`complete`).
    """

    command: tuple[str, ...]
    outputs: tuple[str, ...]

    def argv(self, data: str | Path, work: str | Path) -> list[str]:
        """``command`` with the placeholders filled in."""
        return [part.format(data=data, work=work) for part in self.command]

    def option(self, flag: str) -> list[str] | None:
        """The values ``command`` gives ``flag`` (up to the next option); None when it does not give it."""
        if flag not in self.command:
            return None
        start = self.command.index(flag) + 1
        end = next((i for i in range(start, len(self.command)) if self.command[i].startswith("--")), None)
        return list(self.command[start:end])

    def data_paths(self, data: str | Path, work: str | Path) -> list[Path]:
        """The inputs under the data root the stage reads (its arguments holding ``{data}``)."""
        return [Path(part.format(data=data, work=work)) for part in self.command if "{data}" in part]

    def __str__(self) -> str:
        return "python -m train " + shlex.join(self.command)


@dataclass(frozen=True)
class Recipe:
    """A shipped model version and the stages that rebuild it, in order."""

    name: str
    version: str
    stages: tuple[Stage, ...]
    summary: str

    @property
    def last_training(self) -> Stage:
        """The training stage whose checkpoint (its ``best.pt``, or a soup of its steps) the recipe exports."""
        return [stage for stage in self.stages if stage.command[0] == "train"][-1]

    def commands(self) -> list[str]:
        """The stages as command lines (placeholders kept): what the ONNX metadata records."""
        return [str(stage) for stage in self.stages]


def _scene(name: str) -> str:
    return "{work}/scenes/" + name


def sfm_scene(name: str, options: str = "", suffix: str = "") -> Stage:
    """A multi-view scene of ``DATA/train/multiview/NAME`` in ``WORK/scenes/NAME + suffix``."""
    out = _scene(name + suffix)
    command = ("scene", "sfm", "{data}/train/multiview/" + name, "--out", out, "--support", "9")
    return Stage(command + tuple(shlex.split(options)), (out + "/scene.json",))


def photo_scene(name: str, options: str = "") -> Stage:
    """A single-image scene of the training photos."""
    command = ("scene", "photos", PHOTOS, "--out", _scene(name), "--support", "9", *shlex.split(options))
    return Stage(command, (_scene(name) + "/scene.json",))


def recut(name: str, out: str, options: str) -> Stage:
    """Scene ``name`` cut again (no SfM) as scene ``out``."""
    command = ("recut", _scene(name), "--out", _scene(out), *shlex.split(options))
    return Stage(command, (_scene(out) + "/scene.json",))


def import_onnx(exported: Stage, out: str, calibration: str) -> Stage:
    """The fp32 model of export stage ``exported`` as a trainable checkpoint ``WORK/runs/OUT.pt`` (its batch
    norms rebuilt from scene ``calibration``'s patches: :mod:`train.onnx_import`)."""
    checkpoint = "{work}/runs/" + out + ".pt"
    model = exported.outputs[0]  # the fp32 file, MODEL_SUFFIXES' first
    return Stage(("import-onnx", model, "--out", checkpoint, "--calibration", _scene(calibration)), (checkpoint,))


def training(run: str, scenes: list[str], validation: str, options: str) -> Stage:
    """A training run in ``WORK/runs/RUN``, validated on scene ``validation`` and the held-out photos."""
    command = ("train", "--out", "{work}/runs/" + run, *shlex.split(options), "--scenes", *map(_scene, scenes))
    command += ("--val-scene", _scene(validation), "--val-photos", PHOTOS)
    return Stage(command, ("{work}/runs/" + run + "/result.json",))


def export(
    name: str, run: str, calibration: str, stem: str = "mrdesc", options: str = "", checkpoint: str = "best.pt"
) -> Stage:
    """The fp32, fp16 and int8 models of run ``run``'s ``checkpoint`` in ``WORK/models/NAME``, named as the
    package ships them (``STEM.onnx``, ``STEM-fp16.onnx``, ``STEM-int8.onnx``), with the export's ``options``."""
    out = "{work}/models/" + name + "/" + stem
    command = ("export", "--checkpoint", "{work}/runs/" + run + "/" + checkpoint, "--out", out + ".onnx")
    command += ("--calibration", _scene(calibration), "--recipe", name, *shlex.split(options))
    return Stage(command, tuple(out + suffix + ".onnx" for suffix in MODEL_SUFFIXES.values()))


# the fine-tunes of 0.3.0 and 0.4.0: 256-pair hardest-in-batch batches, lr 5e-4, chosen on 48 tilted photos
FINE_TUNE = "--sampling hardest --in-batch-pairs 256 --lr 5e-4 --select matching-score --val-pairs 48"
AFFINE = [name + "-aa3" for name in MULTIVIEW]

SCENES_020 = (*(sfm_scene(name) for name in (*MULTIVIEW, VALIDATION)), photo_scene("photos"))
TRAIN_020 = training(
    "hardest", ["photos", *MULTIVIEW], VALIDATION, "--sampling hardest --threads 2 --epoch-batches 2000 --minutes 75"
)
SCENES_030 = (photo_scene("photos-tilt", "--max-tilt 2.5 --processes 2"),)
TRAIN_030 = (
    training(
        "tilt256",
        ["photos-tilt", *MULTIVIEW],
        VALIDATION,
        f"{FINE_TUNE} --threads 1 --epoch-batches 250 --minutes 25 --init {{work}}/runs/hardest/best.pt",
    ),
    training(
        "main",
        ["photos-tilt", *MULTIVIEW],
        VALIDATION,
        f"{FINE_TUNE} --threads 2 --epoch-batches 400 --minutes 45 --init {{work}}/runs/tilt256/best.pt",
    ),
)
PHOTOS_TILT_AA3 = photo_scene("photos-tilt-aa3", "--max-tilt 2.5 --max-anisotropy 3 --processes 2")
SCENES_040 = (
    *(recut(name, name + "-aa3", "--max-anisotropy 3") for name in (*MULTIVIEW, VALIDATION)),
    PHOTOS_TILT_AA3,
)
TRAIN_040 = (
    training(
        "aa3",
        ["photos-tilt-aa3", *AFFINE],
        VALIDATION + "-aa3",
        f"{FINE_TUNE} --threads 1 --epoch-batches 250 --minutes 25 --init {{work}}/runs/main/best.pt",
    ),
    training(
        "main-aa3",
        ["photos-tilt-aa3", *AFFINE],
        VALIDATION + "-aa3",
        f"{FINE_TUNE} --threads 2 --epoch-batches 250 --minutes 40 --init {{work}}/runs/aa3/best.pt",
    ),
)

# 0.5.0 from scratch: the multi-view scenes built affine-normalised by SfM directly (not recut from
# 0.2.0's), five of the eight (lund, temple-ring and dino-sparse-ring were not built in time)
MULTIVIEW_050 = ("castle-P30", "et", "fern", "kermit", "monstree")
SCENES_050 = (
    *(sfm_scene(name, "--max-anisotropy 3", "-aa3") for name in (*MULTIVIEW_050, VALIDATION)),
    PHOTOS_TILT_AA3,
)
TRAINING_SCENES_050 = ["photos-tilt-aa3", *(name + "-aa3" for name in MULTIVIEW_050)]
TRAIN_050 = training(
    "triplet-scratch",
    TRAINING_SCENES_050,
    VALIDATION + "-aa3",
    "--loss triplet --unit-length --in-batch-pairs 1024 --lr 1e-3 --select matching-score --val-pairs 48"
    " --threads 2 --epoch-batches 200 --minutes 120",
)

EXPORT_050 = export("mrdesc-0.5.0", "triplet-scratch", "photos-tilt-aa3")
# 0.5.1: the same run exported to take one Baumberg iteration, chosen on validation (docs/MODEL.md, "0.5.1")
EXPORT_051 = export("mrdesc-0.5.1", "triplet-scratch", "photos-tilt-aa3", options="--shape-iterations 1")

# 0.5.2: 0.5.1 fine-tuned on one-iteration patches, each drawn from the affine or the square cut of its
# keypoint (``--other-cuts``; docs/MODEL.md, "Training on square and affine cuts of the same keypoints"),
# 45 minutes and then 35 more from the first run's best step. The shipped runs started from the packaged
# 0.5.1 file through import-onnx, so the chain does too rather than from its own checkpoint.
ONE_ITERATION = "--shape-iterations 1"
AFFINE_IT1, SQUARE_IT1 = "--max-anisotropy 3 " + ONE_ITERATION, "--max-anisotropy 1 " + ONE_ITERATION
VALIDATION_052 = "sceaux-cap3-it1"
SCENES_052 = (
    photo_scene("photos-tilt-aa3-it1", f"--max-tilt 2.5 {AFFINE_IT1} --processes 2"),
    photo_scene("photos-tilt-sq", f"--max-tilt 2.5 {SQUARE_IT1} --processes 2"),  # the same keypoints, square
    *(recut(name + "-aa3", name + "-aa3-it1", AFFINE_IT1) for name in MULTIVIEW_050),
    *(recut(name + "-aa3", name + "-sq", SQUARE_IT1) for name in MULTIVIEW_050),
    recut(VALIDATION + "-aa3", VALIDATION_052, AFFINE_IT1),
)
TRAINING_SCENES_052 = ["photos-tilt-aa3-it1", *(name + "-aa3-it1" for name in MULTIVIEW_050)]
OTHER_CUTS_052 = " ".join(_scene(name.replace("-aa3-it1", "-sq")) for name in TRAINING_SCENES_052)
BOTH_CUTS_BATCHES = (  # everything of the both-cuts runs but their loss
    "--unit-length --in-batch-pairs 1024 --lr 2e-4 --select matching-score --val-pairs 48"
    f" --threads 2 --epoch-batches 100 {ONE_ITERATION} --other-cuts {OTHER_CUTS_052}"
)
BOTH_CUTS = "--loss triplet " + BOTH_CUTS_BATCHES
TRAIN_052 = (
    import_onnx(EXPORT_051, "mrdesc-0.5.1", "castle-P30-aa3"),
    training(
        "both-cuts",
        TRAINING_SCENES_052,
        VALIDATION_052,
        f"--init {{work}}/runs/mrdesc-0.5.1.pt --minutes 45 {BOTH_CUTS}",
    ),
    training(
        "both-cuts-more",
        TRAINING_SCENES_052,
        VALIDATION_052,
        f"--init {{work}}/runs/both-cuts/best.pt --minutes 35 {BOTH_CUTS}",
    ),
)

CALIBRATION_IT1 = "castle-P30-aa3-it1"  # int8 and imports of the one-iteration releases: the cut they read
EXPORT_052 = export("mrdesc-0.5.2", "both-cuts-more", CALIBRATION_IT1)
CHAIN_052 = (*SCENES_050, TRAIN_050, EXPORT_051, *SCENES_052, *TRAIN_052, EXPORT_052)

# 0.5.3: 0.5.2 fine-tuned 35 minutes on both cuts with HyNet's hybrid-similarity triplet loss, in bfloat16
# (docs/MODEL.md, "0.5.3"). The shipped run started from the packaged 0.5.2 file through import-onnx, so the
# chain starts from its own 0.5.2 export.
TRAIN_053 = (
    import_onnx(EXPORT_052, "mrdesc-0.5.2", CALIBRATION_IT1),
    training(
        "hybrid",
        TRAINING_SCENES_052,
        VALIDATION_052,
        f"--init {{work}}/runs/mrdesc-0.5.2.pt --minutes 35 --bf16 --loss hybrid {BOTH_CUTS_BATCHES}",
    ),
)

# 0.5.4: 0.5.3's run continued 35 minutes from its best step with the hybrid loss's alpha at 4, HyNet's 2
# doubled (docs/MODEL.md, "0.5.4")
TRAIN_054 = training(
    "hybrid-alpha4",
    TRAINING_SCENES_052,
    VALIDATION_052,
    f"--init {{work}}/runs/hybrid/best.pt --minutes 35 --bf16 --loss hybrid --hybrid-alpha 4 {BOTH_CUTS_BATCHES}",
)

# 0.5.5: 0.5.4's data and loss from scratch, 240 minutes at 0.5.0's lr and epoch length (docs/MODEL.md, "0.5.5")
TRAIN_055 = training(
    "hybrid-scratch",
    TRAINING_SCENES_052,
    VALIDATION_052,
    "--minutes 240 --bf16 --loss hybrid --hybrid-alpha 4 --unit-length --in-batch-pairs 1024 --lr 1e-3"
    f" --select matching-score --val-pairs 48 --threads 2 --epoch-batches 200 {ONE_ITERATION}"
    f" --other-cuts {OTHER_CUTS_052}",
)


def soup(run: str, checkpoints: tuple[str, ...], out: str) -> Stage:
    """The uniform average (:mod:`train.soup`) of run ``run``'s ``checkpoints``, as ``WORK/runs/RUN/OUT``."""
    folder = "{work}/runs/" + run + "/"
    return Stage(("soup", *(folder + name for name in checkpoints), "--out", folder + out), (folder + out,))


# 0.5.6: the mean of 0.5.5's run's best and last steps (docs/MODEL.md, "0.5.6")
SOUP_056 = soup("hybrid-scratch", ("best.pt", "last.pt"), "soup.pt")

FAST_NETWORK = "--bank-channels 8 16 32 --head-channels 64 32 --head-kernels 1 1"


def fast_recipe(version: str, run: str, network: str, minutes: int, summary: str) -> Recipe:
    """0.5.0's chain, then a fast ``network`` trained on its scenes with 0.5.0's descriptors as a second
    target, exported to run one shape iteration (validation: 0.534 against 0.531 with three for fast-0.5.0,
    0.535 against 0.530 for fast-0.5.1)."""
    name = "mrdesc-" + version
    distill = training(
        run,
        TRAINING_SCENES_050,
        VALIDATION + "-aa3",
        f"--loss triplet --unit-length {network} --teacher {{work}}/models/mrdesc-0.5.0/mrdesc.onnx"
        " --distill-weight 1 --in-batch-pairs 1024 --lr 1e-3 --select matching-score --val-pairs 48 --threads 2"
        f" --epoch-batches 200 --minutes {minutes}",
    )
    fast_export = export(name, run, "photos-tilt-aa3", "mrdesc-fast", "--shape-iterations 1")
    return Recipe(name, version, (*SCENES_050, TRAIN_050, EXPORT_050, distill, fast_export), summary)


def refiner(run: str, options: str) -> Stage:
    """A geometry refiner run on the training photos in ``WORK/runs/RUN`` (:mod:`train.refiner`)."""
    command = ("refiner", PHOTOS, "--out", "{work}/runs/" + run, *shlex.split(options))
    return Stage(command, ("{work}/runs/" + run + "/" + REFINER_FILE,))


def refiner_recipe(version: str, suffix: str, options: str, summary: str) -> Recipe:
    """A geometry refiner's chain: wide augmentation first, then a narrower one at half the learning rate
    from it (chosen on validation, docs/MODEL.md "Geometry refiner"), in runs ``refiner-wide`` and
    ``refiner`` + ``suffix``, both with ``options``."""
    name = "geometry-refiner-" + version
    wide = "refiner-wide" + suffix
    extra = f" {options}" if options else ""
    return Recipe(
        name,
        version,
        (
            refiner(wide, f"--minutes 15 --augment-turn 45 --augment-log-size 0.35 --lr 1e-3{extra}"),
            refiner(
                "refiner" + suffix,
                f"--minutes 20 --init {{work}}/runs/{wide}/last.pt --augment-turn 15 --augment-log-size 0.25"
                f" --lr 5e-4{extra} --recipe {name}",
            ),
        ),
        summary,
    )


# 1.0, the refiner beside 0.5.0: it reads 0.5.0's affine shapes (cap 3, 3 iterations), not its weights
REFINER_10 = refiner_recipe(
    "1.0", "", "", "keypoint angle and size corrections, 15 + 20 minutes on SIFT pairs of warped training photos"
)
# the shipped refiner: 1.0's recipe on affine shapes of one Baumberg iteration, those 0.5.1 runs (docs/MODEL.md,
# "0.5.1")
REFINER_11 = refiner_recipe(
    "1.1", "-it1", "--shape-iterations 1", "1.0's recipe on one-iteration affine shapes, 0.5.1's"
)
REFINER_RECIPES = (REFINER_10.name, REFINER_11.name)

RECIPES = {
    recipe.name: recipe
    for recipe in (
        Recipe(
            "mrdesc-0.2.0",
            "0.2.0",
            (*SCENES_020, TRAIN_020, export("mrdesc-0.2.0", "hardest", "photos")),
            "lean bank, hardest-in-batch on 8 SfM scenes and the photo scene, 75 minutes from scratch",
        ),
        Recipe(
            "mrdesc-0.3.0",
            "0.3.0",
            (*SCENES_020, TRAIN_020, *SCENES_030, *TRAIN_030, export("mrdesc-0.3.0", "main", "photos-tilt")),
            "0.2.0 fine-tuned 25 + 45 minutes on tilted photo scenes with 256-pair batches",
        ),
        Recipe(
            "mrdesc-0.4.0",
            "0.4.0",
            (
                *(*SCENES_020, TRAIN_020, *SCENES_030, *TRAIN_030, *SCENES_040, *TRAIN_040),
                export("mrdesc-0.4.0", "main-aa3", "photos-tilt-aa3"),
            ),
            "0.3.0 fine-tuned 25 + 40 minutes on affine-shape-normalised patches (cap 3)",
        ),
        Recipe(
            "mrdesc-0.5.0",
            "0.5.0",
            (*SCENES_050, TRAIN_050, EXPORT_050),
            "HardNet's triplet loss on unit-length descriptors, 1,024-pair batches, 120 minutes from scratch",
        ),
        Recipe(
            "mrdesc-0.5.1",
            "0.5.1",
            (*SCENES_050, TRAIN_050, EXPORT_051),
            "0.5.0's network, run with one affine shape iteration instead of three",
        ),
        Recipe(
            "mrdesc-0.5.2",
            "0.5.2",
            CHAIN_052,
            "0.5.1 fine-tuned 45 + 35 minutes on one-iteration patches, each from the affine or the square cut",
        ),
        Recipe(
            "mrdesc-0.5.3",
            "0.5.3",
            (*CHAIN_052, *TRAIN_053, export("mrdesc-0.5.3", "hybrid", CALIBRATION_IT1)),
            "0.5.2 fine-tuned 35 minutes on both cuts with HyNet's hybrid-similarity triplet loss, in bfloat16",
        ),
        Recipe(
            "mrdesc-0.5.4",
            "0.5.4",
            (*CHAIN_052, *TRAIN_053, TRAIN_054, export("mrdesc-0.5.4", "hybrid-alpha4", CALIBRATION_IT1)),
            "0.5.3's run continued 35 minutes with the hybrid loss at alpha 4, in bfloat16",
        ),
        Recipe(
            "mrdesc-0.5.5",
            "0.5.5",
            (*SCENES_050, *SCENES_052, TRAIN_055, export("mrdesc-0.5.5", "hybrid-scratch", CALIBRATION_IT1)),
            "0.5.4's data and hybrid loss (alpha 4) from scratch, 240 minutes in bfloat16",
        ),
        Recipe(
            "mrdesc-0.5.6",
            "0.5.6",
            (
                *SCENES_050,
                *SCENES_052,
                TRAIN_055,
                SOUP_056,
                export("mrdesc-0.5.6", "hybrid-scratch", CALIBRATION_IT1, checkpoint="soup.pt"),
            ),
            "the mean of 0.5.5's run's best (step 3,600) and last (step 4,990) weights",
        ),
        # a third of 0.5.0's multiply-adds (a bank of 8, 16 and 32 channels, a 1x1 head of 64 and 32); the
        # shipped fast models distilled the packaged 0.5.0 model, a rebuild distils its own
        fast_recipe(
            "fast-0.5.0",
            "fast-distill",
            FAST_NETWORK,
            80,
            "a third of 0.5.0's multiply-adds, 80 minutes from scratch with 0.5.0 as teacher beside the triplet loss",
        ),
        # its three views at 32 x 32 and a 3x3 stride-1 first convolution (1.3x the inference speed)
        fast_recipe(
            "fast-0.5.1",
            "fast32-distill",
            FAST_NETWORK + " --view-size 32 --first-conv 3 1",
            70,
            "fast-0.5.0 with 32 x 32 views and a 3x3 first convolution, 70 minutes with 0.5.0 as teacher",
        ),
        REFINER_10,
        REFINER_11,
    )
}
