import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from skimage import data

from cvmrdesc import cpu
from cvmrdesc.patches import PatchSampler, to_gray_float
from cvmrdesc.runtime import DescriptorSession
from tests.helpers import REPO
from train import training
from train.checkpoint import file_sha256
from train.data.ps import PSScene, read_ps, to_uint8, track_pairs, write_ps
from train.data.sfm import labelled_test_pairs
from train.export import export, model_metadata
from train.losses import HYBRID_MARGIN, distillation_loss, triplet_margin_loss
from train.model import Architecture, MRDescNet, from_architecture
from train.sampling import HardestInBatchSampler, PatchStore
from train.teacher import Teacher
from train.training import TrainConfig, batch_loss, train

SUPPORT = 9.0


def warped_scene(image: np.ndarray, folder: Path, seed: int) -> None:
    """A multi-view-like PS scene without SfM: SIFT points of ``image`` seen in three random similarity
    warps of it (exact projections), with test pairs."""
    rng = np.random.default_rng(seed)
    keypoints = cv2.SIFT_create(300).detect(image, None)
    geometry = np.array([(k.pt[0], k.pt[1], k.size, k.angle) for k in keypoints], np.float32)
    geometry = geometry[np.unique(geometry[:, :2].round(), axis=0, return_index=True)[1]][:150]
    h, w = image.shape
    patches, info = [], []
    for view in range(3):
        angle, scale = rng.uniform(-20, 20), rng.uniform(0.8, 1.2)
        M = cv2.getRotationMatrix2D((w / 2, h / 2), angle, scale)
        warped = cv2.warpAffine(image, M, (w, h), borderMode=cv2.BORDER_REFLECT_101)
        xy = geometry[:, :2] @ M[:, :2].T + M[:, 2]
        g = np.c_[xy, geometry[:, 2] * scale, (geometry[:, 3] - angle) % 360].astype(np.float32)
        patches.append(to_uint8(PatchSampler(to_gray_float(warped), SUPPORT)(g)))
        info.append(np.c_[np.arange(len(g)), np.full(len(g), view), g])
    info_array = np.concatenate(info)
    order = np.argsort(info_array[:, 0], kind="stable")
    info_array, patch_array = info_array[order], np.concatenate(patches)[order]
    pid = info_array[:, 0].astype(np.int64)
    matches = np.concatenate([track_pairs(np.flatnonzero(pid == p)) for p in np.unique(pid)])
    write_ps(folder, PSScene(patch_array, info_array, matches, labelled_test_pairs(matches, info_array, rng, 400)))
    (folder / "scene.json").write_text(json.dumps({"kind": "multi-view", "support": SUPPORT}))


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> tuple[list[str], str]:
    root = tmp_path_factory.mktemp("scenes")
    train_scenes = []
    for i, name in enumerate(("astronaut", "coffee", "chelsea")):
        gray = cv2.cvtColor(getattr(data, name)(), cv2.COLOR_RGB2GRAY)
        warped_scene(gray, root / name, seed=i)
        train_scenes.append(str(root / name))
    warped_scene(np.ascontiguousarray(data.camera()), root / "val", seed=9)
    return train_scenes, str(root / "val")


def config(out, scenes, **kw) -> TrainConfig:
    train_scenes, val = scenes
    base = dict(out=str(out), scenes=train_scenes, val_scene=val, minutes=30, threads=2, log_every=10, pool=3000)
    return TrainConfig(**{**base, **kw})


@pytest.mark.slow
def test_mined_training_learns_validates_each_epoch_and_resumes(tmp_path, scenes):
    state = train(config(tmp_path, scenes, sampling="mined", epoch_batches=20, max_steps=80))
    losses = [loss for _, loss in state["loss"]]
    assert state["step"] == 80 and state["epoch"] == 4 and len(losses) == 8
    assert np.mean(losses[-2:]) < 0.8 * np.mean(losses[:2])
    history = state["history"]
    assert [h["epoch"] for h in history] == [0, 1, 2, 3, 4]  # the last epoch ends at the last step
    # 80 steps on 3 toy scenes: FPR95 on 400 validation pairs wanders by a few points from run to run
    # (two torch threads), so ask for an improvement at some epoch, not at the last one
    assert min(h["val_fpr95"] for h in history[1:]) < history[0]["val_fpr95"]
    best = torch.load(tmp_path / "best.pt", weights_only=True)
    assert best["val_fpr95"] == min(h["val_fpr95"] for h in history) and best["support"] == SUPPORT
    # Resume: step, epoch, optimiser and history continue from last.pt
    resumed = train(config(tmp_path, scenes, sampling="mined", epoch_batches=20, max_steps=90))
    assert resumed["step"] == 90 and resumed["history"][: len(history)] == history
    assert torch.load(tmp_path / "last.pt", weights_only=True)["state"]["step"] == 90


@pytest.mark.slow
def test_hardest_in_batch_recipe_trains_and_can_keep_the_best_matching_score(tmp_path, scenes):
    photos = tmp_path / "photos"
    photos.mkdir()
    for name in ("brick", "camera", "coins", "moon"):  # held out with holdout_every=2: brick and coins
        cv2.imwrite(str(photos / f"{name}.png"), getattr(data, name)())
    run = config(tmp_path / "run", scenes, sampling="hardest", in_batch_pairs=32, epoch_batches=15, max_steps=30)
    run.val_photos, run.holdout_every, run.select = str(photos), 2, "matching-score"
    state = train(run)
    assert state["step"] == 30 and state["epoch"] == 2 and all(np.isfinite(loss) for _, loss in state["loss"])
    scores = [h["val_matching_score"] for h in state["history"]]
    assert len(scores) == 3 and all(0 < s <= 1 for s in scores)
    best = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    assert best["val_matching_score"] == max(scores) and state["best_val"] == -max(scores)


@pytest.mark.parametrize("geometry", [{"support": 12.0}, {"support": SUPPORT, "max_anisotropy": 3.0}])
def test_scenes_must_share_one_patch_geometry(tmp_path, scenes, geometry):
    other = tmp_path / "other"
    warped_scene(np.ascontiguousarray(data.camera()), other, seed=3)
    (other / "scene.json").write_text(json.dumps({"kind": "multi-view", **geometry}))
    with pytest.raises(ValueError, match="different \\(support, max_anisotropy\\)"):
        train(config(tmp_path / "run", (scenes[0] + [str(other)], scenes[1]), max_steps=1))


def one_iteration_scene(folder: Path, seed: int) -> str:
    warped_scene(np.ascontiguousarray(data.camera()), folder, seed=seed)
    (folder / "scene.json").write_text(json.dumps({"kind": "multi-view", "support": SUPPORT, "shape_iterations": 1}))
    return str(folder)


def test_scenes_cut_at_another_shape_iteration_count_than_the_run_are_refused(tmp_path, scenes):
    other = one_iteration_scene(tmp_path / "other", seed=3)
    with pytest.raises(ValueError, match="cut at 1 shape iterations; this run validates and exports at 3"):
        train(config(tmp_path / "run", (scenes[0] + [other], scenes[1]), max_steps=1))
    with pytest.raises(ValueError, match="cut at 3 shape iterations; this run validates and exports at 1"):
        train(config(tmp_path / "run", (scenes[0] + [other], scenes[1]), max_steps=1, shape_iterations=1))
    with pytest.raises(ValueError, match="--shape-iterations"):
        train(config(tmp_path / "run", scenes, max_steps=1, shape_iterations=0))


def test_a_run_on_one_iteration_scenes_exports_a_model_that_runs_one(tmp_path):
    train_scene, val = one_iteration_scene(tmp_path / "one", seed=3), one_iteration_scene(tmp_path / "val", seed=4)
    run = tmp_path / "run"
    train(config(run, ([train_scene], val), max_steps=2, epoch_batches=2, shape_iterations=1))
    ckpt = torch.load(run / "best.pt", weights_only=True)
    model = from_architecture(ckpt["config"]["architecture"])
    model.load_state_dict(ckpt["model"])
    export(model, tmp_path / "m.onnx", model_metadata(ckpt, model))
    assert DescriptorSession(tmp_path / "m.onnx").info.shape_iterations == 1


@pytest.mark.slow
def test_data_parallel_on_cpu_with_two_processes(tmp_path, scenes):
    train_scenes, val = scenes
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29533"]
    command += ["-m", "train", "train", "--out", str(tmp_path), "--scenes", *train_scenes, "--val-scene", val]
    command += ["--device", "cpu", "--epoch-batches", "8", "--max-steps", "6", "--pool", "2000", "--threads", "1"]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    ckpt = torch.load(tmp_path / "last.pt", weights_only=True)
    assert ckpt["state"]["step"] == 6 and len(ckpt["rng"]) == 2  # one sampler state per rank
    assert ckpt["rng"][0] != ckpt["rng"][1]


def test_resume_refuses_scenes_of_another_patch_geometry(tmp_path, scenes):
    train(config(tmp_path / "run", scenes, max_steps=1))
    last = tmp_path / "run" / "last.pt"
    ckpt = torch.load(last, weights_only=True)
    assert (ckpt["support"], ckpt["max_anisotropy"]) == (SUPPORT, 1.0)
    torch.save({**ckpt, "max_anisotropy": 3.0}, last)
    with pytest.raises(ValueError, match="was trained on"):
        train(config(tmp_path / "run", scenes, max_steps=2))


@pytest.mark.parametrize("site", ["init", "last"])
def test_crafted_init_or_last_checkpoint_is_refused_and_not_run(tmp_path, scenes, site, capsys):
    from tests.helpers import crafted_torch_file, train_command
    from train.checkpoint import CheckpointError

    marker, out = tmp_path / "marker", tmp_path / "run"
    out.mkdir()
    path = crafted_torch_file(tmp_path / "init.pt" if site == "init" else out / "last.pt", marker, "model")
    run = config(out, scenes, max_steps=1, init=str(path) if site == "init" else None)
    with pytest.raises(CheckpointError, match=path.name):
        train(run)
    assert not marker.exists()
    command = ["--out", str(out), "--scenes", *scenes[0], "--max-steps", "1"]
    with pytest.raises(SystemExit) as exit_info:
        train_command(["train", *command, *(["--init", str(path)] if site == "init" else [])])
    assert exit_info.value.code == 2 and path.name in capsys.readouterr().err
    assert not marker.exists() and not (out / "best.pt").exists()


def test_cli_refuses_scene_folders_that_are_missing_or_not_ps_scenes(tmp_path, scenes, capsys):
    from tests.helpers import train_command

    (tmp_path / "photos").mkdir()
    for bad, says in ((tmp_path / "missing", "not found"), (tmp_path / "photos", "not a PS scene")):
        with pytest.raises(SystemExit) as exit_info:
            train_command(
                ["train", "--out", str(tmp_path / "run"), "--scenes", scenes[0][0], str(bad), "--max-steps", "1"]
            )
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and str(bad) in err and says in err
    with pytest.raises(SystemExit) as exit_info:
        train_command(
            ["train", "--out", str(tmp_path / "run"), "--scenes", *scenes[0], "--val-scene", str(tmp_path / "missing")]
        )
    assert exit_info.value.code == 2 and "--val-scene" in capsys.readouterr().err
    assert not (tmp_path / "run" / "last.pt").exists()


@pytest.fixture(scope="module")
def photo_scene(tmp_path_factory) -> str:
    """A single-image-kind scene (patches grouped per view image, no test pairs)."""
    folder = tmp_path_factory.mktemp("photo") / "photos"
    warped_scene(cv2.cvtColor(data.coffee(), cv2.COLOR_RGB2GRAY), folder, seed=5)
    (folder / "test_pairs.txt").unlink()
    (folder / "scene.json").write_text(json.dumps({"kind": "single-image", "support": SUPPORT}))
    return str(folder)


@pytest.mark.parametrize("recipe", ["hardest", "mined"])
def test_training_on_photo_scenes_alone(tmp_path, photo_scene, recipe):
    run = TrainConfig(out=str(tmp_path), scenes=[photo_scene], sampling=recipe, threads=2, max_steps=3)
    run.epoch_batches, run.pool, run.in_batch_pairs = 3, 450, 16
    state = train(run)
    assert state["step"] == 3 and all(np.isfinite(loss) for loss in state["loss"] or [0.0])
    assert torch.load(tmp_path / "last.pt", weights_only=True)["state"]["step"] == 3


def test_a_crash_after_validation_leaves_last_pt_in_step_with_best_pt_and_the_log(tmp_path, scenes, monkeypatch):
    import train.training as module

    real_step, calls = module.step, []

    def crashing(run, batch):
        calls.append(1)
        if len(calls) == 4:  # after the validations at steps 0 and 3, before any timed checkpoint
            raise KeyboardInterrupt
        return real_step(run, batch)

    monkeypatch.setattr(module, "step", crashing)
    with pytest.raises(KeyboardInterrupt):
        train(config(tmp_path, scenes, epoch_batches=3, max_steps=9, checkpoint_minutes=30, in_batch_pairs=16))
    last = torch.load(tmp_path / "last.pt", weights_only=True)
    logged = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    best = torch.load(tmp_path / "best.pt", weights_only=True)
    assert [h["step"] for h in last["state"]["history"]] == [h["step"] for h in logged] == [0, 3]
    assert last["state"]["step"] == 3 and last["state"]["best_step"] == best["step"]


@pytest.mark.parametrize(
    "change", [{"lr": 5e-4}, {"sampling": "mined"}, {"epoch_batches": 7}, {"bf16": True}, {"drop_scene": True}]
)
def test_resume_refuses_a_last_pt_of_other_settings_naming_them(tmp_path, scenes, change):
    train(config(tmp_path / "run", scenes, max_steps=1, in_batch_pairs=16))
    if change.pop("drop_scene", False):
        changed = config(tmp_path / "run", (scenes[0][:2], scenes[1]), max_steps=2, in_batch_pairs=16)
        field = "scenes"
    else:
        changed = config(tmp_path / "run", scenes, max_steps=2, in_batch_pairs=16, **change)
        field = next(iter(change))
    with pytest.raises(ValueError, match=f"last.pt.*{field}"):
        train(changed)
    # the run-control fields may change: more steps, minutes, threads, another checkpoint interval
    more = config(tmp_path / "run", scenes, max_steps=2, in_batch_pairs=16, minutes=31, threads=1)
    assert train(more)["step"] == 2


def test_weights_of_another_architecture_are_refused_naming_the_file(tmp_path, scenes):
    init = tmp_path / "small.pt"
    torch.save({"model": MRDescNet(Architecture(bank_channels=(8, 16, 16))).state_dict()}, init)
    with pytest.raises(ValueError, match="small.pt.*do not fit"):
        train(config(tmp_path / "run", scenes, max_steps=1, init=str(init)))
    train(config(tmp_path / "run", scenes, max_steps=1, in_batch_pairs=16))
    last = tmp_path / "run" / "last.pt"
    ckpt = torch.load(last, weights_only=True)
    torch.save({**ckpt, "model": torch.load(init, weights_only=True)["model"]}, last)
    with pytest.raises(ValueError, match="last.pt.*do not fit"):
        train(config(tmp_path / "run", scenes, max_steps=2, in_batch_pairs=16))


@pytest.mark.parametrize(
    "change, message",
    [
        ({"loss": "triplet"}, "--loss triplet needs --unit-length"),
        ({"loss": "hybrid"}, "--loss hybrid needs --unit-length"),
        ({"architecture": Architecture(unit_length=True)}, "--loss contrastive needs --no-unit-length"),
        ({"loss": "triplet", "architecture": Architecture(unit_length=True), "sampling": "mined"}, "--sampling"),
        ({"init_partial": True}, "--init-partial needs --init"),
        ({"loss": "hinge"}, "unknown loss"),
        ({"sos_weight": 1.0}, "--sos-weight needs a triplet loss"),
        ({"loss": "triplet", "architecture": Architecture(unit_length=True), "sos_weight": -1.0}, "finite and >= 0"),
        (
            {"loss": "triplet", "architecture": Architecture(unit_length=True), "hybrid_alpha": 4.0},
            "needs --loss hybrid",
        ),
        (
            {"loss": "hybrid", "architecture": Architecture(unit_length=True), "hybrid_alpha": -1.0},
            "--hybrid-alpha must",
        ),
    ],
)
def test_loss_and_init_options_that_do_not_fit_are_refused_before_training(tmp_path, scenes, change, message):
    with pytest.raises(ValueError, match=message):
        train(config(tmp_path / "run", scenes, max_steps=1, **change))
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("loss", ["triplet", "hybrid"])
def test_triplet_losses_train_unit_length_descriptors(tmp_path, scenes, loss):
    run = config(tmp_path / "run", scenes, loss=loss, architecture=Architecture(unit_length=True))
    run.in_batch_pairs, run.max_steps = 32, 3
    state = train(run)
    assert state["step"] == 3 and 0 < state["history"][-1]["val_fpr95"] < 1
    net = MRDescNet(Architecture(unit_length=True)).eval()
    net.load_state_dict(torch.load(tmp_path / "run" / "last.pt", weights_only=True)["model"])
    with torch.no_grad():
        torch.testing.assert_close(net(torch.rand(4, 1, 96, 96)).norm(dim=1), torch.ones(4))


def test_second_order_term_adds_to_the_first_steps_loss(tmp_path, scenes):
    first = {}
    for weight in (0.0, 1.0):
        run = config(tmp_path / f"sos{weight}", scenes, loss="triplet", architecture=Architecture(unit_length=True))
        run.in_batch_pairs, run.max_steps, run.log_every, run.sos_weight = 32, 1, 1, weight
        first[weight] = train(run)["loss"][0][1]  # the same batch and weights: only the term differs
    assert first[1.0] - first[0.0] > 1e-2 and first[0.0] > 0  # far above the term's 1e-6 floor


def test_partial_init_takes_the_tensors_that_fit_a_changed_head(tmp_path, scenes, caplog):
    init = tmp_path / "full.pt"
    source = MRDescNet()
    with torch.no_grad():  # batch-norm statistics of its own, unlike a fresh network's zeros and ones
        source.train()(torch.rand(8, 1, 96, 96))
    assert source.state_dict()["head.4.running_mean"].abs().max() > 0
    torch.save({"model": source.state_dict()}, init)
    lean = Architecture(head_kernels=(1, 1))
    with pytest.raises(ValueError, match="full.pt.*do not fit"):  # a changed architecture needs the flag
        train(config(tmp_path / "strict", scenes, max_steps=1, init=str(init), architecture=lean))
    with caplog.at_level("INFO", logger="train"):
        train(config(tmp_path / "run", scenes, max_steps=0, init=str(init), architecture=lean, init_partial=True))
    assert "head.3.weight, head.4.weight, head.4.bias, head.4.running_mean" in caplog.text  # its norm too
    trained = torch.load(tmp_path / "run" / "last.pt", weights_only=True)["model"]
    for kept in ("bank.0.weight", "bank.1.running_var", "head.0.weight", "head.1.running_mean", "fc.weight"):
        torch.testing.assert_close(trained[kept], source.state_dict()[kept])
    assert trained["head.3.weight"].shape == (64, 128, 1, 1)
    assert torch.equal(trained["head.4.running_mean"], torch.zeros(64))  # not the 3x3 conv's statistics
    counter = {"bank.1.num_batches_tracked": torch.tensor(5)}  # fits any network, but is no weight
    for name, weights in (("unrelated", {"other.weight": torch.zeros(3)}), ("counter", counter)):
        torch.save({"model": weights}, tmp_path / f"{name}.pt")
        with pytest.raises(ValueError, match=f"{name}.pt: no tensor fits"):
            train(config(tmp_path / "none", scenes, max_steps=1, init=str(tmp_path / f"{name}.pt"), init_partial=True))


def test_a_config_recorded_before_the_loss_and_unit_length_options_compares_equal_to_their_defaults(tmp_path):
    from dataclasses import asdict

    from train.training import differing_fields

    now = TrainConfig(out=str(tmp_path), scenes=[str(tmp_path)])
    recorded = json.loads(json.dumps(asdict(now)))
    del recorded["loss"], recorded["init_partial"], recorded["architecture"]["unit_length"]
    assert differing_fields(recorded, now) == {}
    changed = TrainConfig(out=str(tmp_path), scenes=[str(tmp_path)], architecture=Architecture(unit_length=True))
    assert set(differing_fields(recorded, changed)) == {"architecture"}


def test_train_never_overwrites_an_input_or_another_run_without_overwrite(tmp_path, scenes, capsys):
    from tests.helpers import train_command

    train_scenes, val = scenes
    run = tmp_path / "run2"
    run.mkdir()
    torch.save({"model": MRDescNet().state_dict()}, run / "best.pt")
    before = (run / "best.pt").read_bytes()
    base = ["train", "--scenes", *train_scenes, "--val-scene", val, "--max-steps", "1", "--in-batch-pairs", "16"]
    for out, extra, says in (
        (run, ["--init", run / "best.pt"], "the input"),  # --init inside --out, with --overwrite too
        (run, ["--init", run / "best.pt", "--overwrite"], "the input"),
        (train_scenes[0], [], "the input"),  # a scene folder the run reads
        (run, [], "--overwrite"),  # a folder of another run without last.pt
    ):
        with pytest.raises(SystemExit) as exit_info:
            train_command([*base, "--out", out, *extra])
        err = capsys.readouterr().err
        assert exit_info.value.code == 2 and "--out" in err and says in err, err
    assert (run / "best.pt").read_bytes() == before and sorted(p.name for p in run.iterdir()) == ["best.pt"]
    (run / "log.jsonl").write_text('{"step": 99}\n')
    train_command([*base, "--out", run, "--overwrite"])  # replaced, not mixed: a fresh log
    assert [json.loads(line)["step"] for line in (run / "log.jsonl").read_text().splitlines()] == [0, 1]
    train_command([*base, "--out", run, "--max-steps", "2"])  # a resume needs no --overwrite
    assert torch.load(run / "last.pt", weights_only=True)["state"]["step"] == 2


def test_result_json_records_the_config_and_goes_when_the_run_resumes(tmp_path, scenes, monkeypatch):
    import train.training as module

    train(config(tmp_path, scenes, max_steps=1, in_batch_pairs=16))
    result = json.loads((tmp_path / "result.json").read_text())
    assert result["step"] == 1 and result["config"]["max_steps"] == 1 and result["config"]["in_batch_pairs"] == 16

    def crash(run, batch):
        raise KeyboardInterrupt

    monkeypatch.setattr(module, "step", crash)
    with pytest.raises(KeyboardInterrupt):  # resumed for more steps, stopped: the run is not complete
        train(config(tmp_path, scenes, max_steps=3, in_batch_pairs=16))
    assert not (tmp_path / "result.json").exists()


def exported_teacher(path: Path, seed: int, max_anisotropy: float = 1.0, unit_length: bool = True, **metadata) -> Path:
    """A random network exported as a cvmrdesc model of the toy scenes' patch geometry."""
    torch.manual_seed(seed)
    net = MRDescNet(Architecture(unit_length=unit_length)).eval()
    meta = {"version": "test", "patch_size": 96, "support": SUPPORT, "descriptor_size": 128}
    export(net, path, {**meta, "max_anisotropy": max_anisotropy, "architecture": net.architecture(), **metadata})
    return path


class Recording(torch.nn.Module):
    """A network that keeps what it was given."""

    def __init__(self, net: torch.nn.Module):
        super().__init__()
        self.net, self.inputs = net, []

    def forward(self, patches: torch.Tensor) -> torch.Tensor:
        self.inputs.append(patches.detach().clone())
        return self.net(patches)


class RecordingTeacher:
    """Targets that depend on each patch's pixels, so that any reordering changes the loss."""

    def __init__(self):
        self.inputs = []

    def describe(self, patches: np.ndarray, device: str) -> torch.Tensor:
        self.inputs.append(patches.copy())
        return torch.nn.functional.normalize(torch.from_numpy(patches.reshape(len(patches), -1)[:, ::72][:, :128]))


def test_the_teacher_describes_exactly_the_patches_the_network_sees(scenes):
    store = PatchStore(scenes[0], 0.5)
    batch = HardestInBatchSampler(store, 16).batch(np.random.default_rng(0))
    torch.manual_seed(0)
    net, teacher = Recording(MRDescNet(Architecture(unit_length=True))), RecordingTeacher()
    args = (net, store, batch)
    plain = batch_loss(*args, np.random.default_rng(1), "hardest", "cpu", "triplet")[0]
    distilled = batch_loss(*args, np.random.default_rng(1), "hardest", "cpu", "triplet", 0.0, teacher, 3.0)[0]
    seen = net.inputs[-1]
    assert torch.equal(net.inputs[0], seen)  # the same perturbations: only the term differs
    given = teacher.inputs[0]
    assert given.dtype == np.float32 and given.min() >= 0 and given.max() <= 1 and given.max() > 0.5
    np.testing.assert_array_equal(given, seen[:, 0].numpy())  # the same patches, in the same order
    term = distillation_loss(net.net(seen), teacher.describe(given, "cpu"))
    torch.testing.assert_close(distilled, plain + 3.0 * term)


def test_hybrid_alpha_is_the_alpha_of_the_hybrid_loss_on_the_batch(scenes):
    store = PatchStore(scenes[0], 0.5)
    batch = HardestInBatchSampler(store, 16).batch(np.random.default_rng(0))
    torch.manual_seed(0)
    net = MRDescNet(Architecture(unit_length=True))

    def loss(**alpha) -> tuple:
        return batch_loss(net, store, batch, np.random.default_rng(1), "hardest", "cpu", "hybrid", **alpha)

    value, positive, negatives = loss(hybrid_alpha=4.0)
    by_hand = triplet_margin_loss(torch.from_numpy(positive), torch.from_numpy(negatives), HYBRID_MARGIN, 4.0)
    torch.testing.assert_close(value, by_hand)
    default, positive_2, _ = loss()  # HyNet's 2: the same batch and distances, another loss
    np.testing.assert_array_equal(positive_2, positive)
    torch.testing.assert_close(
        default, triplet_margin_loss(torch.from_numpy(positive), torch.from_numpy(negatives), HYBRID_MARGIN, 2.0)
    )
    assert abs(float(value - default)) > 1e-2


def test_bf16_runs_the_forward_in_bfloat16_and_gives_float32_gradients_close_to_float32s(scenes):
    store = PatchStore(scenes[0], 0.5)
    batch = HardestInBatchSampler(store, 32).batch(np.random.default_rng(0))
    torch.manual_seed(0)
    net = MRDescNet(Architecture(unit_length=True))
    seen = []
    net.bank[0].register_forward_hook(lambda module, inputs, output: seen.append(output.dtype))
    losses, gradients = {}, {}
    for bf16 in (False, True):
        net.zero_grad()
        loss = batch_loss(net, store, batch, np.random.default_rng(1), "hardest", "cpu", "triplet", bf16=bf16)[0]
        loss.backward()
        losses[bf16] = loss
        gradients[bf16] = torch.cat([p.grad.flatten() for p in net.parameters()])
    assert seen == [torch.float32, torch.bfloat16]  # the convolutions ran in bfloat16 only when asked
    assert losses[True].dtype == gradients[True].dtype == torch.float32
    assert losses[True] != losses[False]  # not the float32 computation again
    torch.testing.assert_close(losses[True], losses[False], rtol=2e-2, atol=0)
    cosine = torch.nn.functional.cosine_similarity(gradients[True], gradients[False], dim=0)
    assert cosine > 0.95, cosine


@pytest.mark.parametrize("flags, warned", [(frozenset({"avx2"}), True), (frozenset({"avx512_bf16"}), False)])
def test_bf16_without_bfloat16_instructions_is_warned_about(tmp_path, scenes, monkeypatch, caplog, flags, warned):
    monkeypatch.setattr(cpu, "cpu_flags", lambda: flags)
    training.set_up_process(config(tmp_path / "run", scenes, bf16=True, device="cpu"))
    assert ("--bf16 on a CPU without AVX-512 BF16" in caplog.text) == warned


def teacher_distance(student_weights: dict, teacher: Path, patches: np.ndarray) -> float:
    net = MRDescNet(Architecture(unit_length=True)).eval()
    net.load_state_dict(student_weights)
    with torch.no_grad():
        student = net(torch.from_numpy(patches[:, None])).numpy()
    target = DescriptorSession(teacher, num_threads=1).run(patches)
    return float(np.square(student - target).sum(1).mean())


@pytest.mark.slow
def test_distillation_draws_the_network_to_the_teachers_descriptors(tmp_path, scenes):
    teacher = exported_teacher(tmp_path / "teacher.onnx", seed=1)
    run = config(tmp_path / "run", scenes, loss="triplet", architecture=Architecture(unit_length=True))
    run.in_batch_pairs, run.max_steps, run.teacher, run.distill_weight, run.seed = 32, 0, str(teacher), 10.0, 2
    train(run)
    start = torch.load(tmp_path / "run" / "last.pt", weights_only=True)["model"]
    run.max_steps = 40
    train(run)
    last = torch.load(tmp_path / "run" / "last.pt", weights_only=True)
    held_out = read_ps(scenes[1]).patches[:200].astype(np.float32) / 255  # described, never the batch
    before, after = teacher_distance(start, teacher, held_out), teacher_distance(last["model"], teacher, held_out)
    assert before > 0.5 and after < 0.5 * before  # two random unit-length networks: far apart at the start
    assert last["teacher_sha256"] == file_sha256(teacher)
    exported_teacher(teacher, seed=3)  # another teacher at the same path
    with pytest.raises(ValueError, match="trained with another teacher"):
        train(run)


@pytest.mark.parametrize(
    "problem, message",
    [
        ("missing", "--teacher: descriptor model not found"),
        ("int8", "is an int8 model: distil from the fp32 one"),
        ("geometry", r"trained on \(support, max_anisotropy\) \(9.0, 3.0\), the scenes give \(9.0, 1.0\)"),
        ("contrastive", "gives descriptors not of unit length, the network's are of unit length"),
        ("architecture", "metadata architecture = 'lean' is not a dictionary"),
        ("weight", "--distill-weight must be finite and > 0"),
        ("no teacher", "--distill-weight needs --teacher"),
    ],
)
def test_a_teacher_that_does_not_fit_is_refused_before_training(tmp_path, scenes, problem, message):
    teacher = tmp_path / "teacher.onnx"
    extra = {"int8": {"precision": "int8"}, "architecture": {"architecture": "lean"}}.get(problem, {})
    if problem not in ("missing", "no teacher"):
        anisotropy = 3.0 if problem == "geometry" else 1.0
        exported_teacher(teacher, 0, anisotropy, unit_length=problem != "contrastive", **extra)
    run = config(tmp_path / "run", scenes, loss="triplet", architecture=Architecture(unit_length=True), max_steps=1)
    run.teacher = None if problem == "no teacher" else str(teacher)
    run.distill_weight = {"weight": 0.0, "no teacher": 2.0}.get(problem, 1.0)
    with pytest.raises((ValueError, FileNotFoundError), match=message):
        train(run)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("recorded, support", [(SUPPORT, 12.0), (None, SUPPORT)])
def test_a_teacher_is_judged_by_the_support_it_was_trained_at(tmp_path, recorded, support):
    # export writes the scenes' support as training_support, and may ship another support chosen later
    teacher = exported_teacher(tmp_path / "teacher.onnx", 0, support=support, training_support=recorded)
    assert len(Teacher(teacher, (SUPPORT, 1.0), Architecture(unit_length=True)).sha256) == 64


def other_cut(scene: str, folder: Path, support: float = SUPPORT) -> str:
    """``scene``'s keypoints with other patches (here mirrored), as ``train recut`` would write them."""
    ps = read_ps(scene)
    write_ps(folder, PSScene(np.ascontiguousarray(ps.patches[:, :, ::-1]), ps.info, ps.matches))
    (folder / "scene.json").write_text(json.dumps({"kind": "multi-view", "support": support, "max_anisotropy": 3.0}))
    return str(folder)


def test_a_run_with_other_cuts_trains_on_them_and_records_them(tmp_path, scenes):
    cut = other_cut(scenes[0][0], tmp_path / "astronaut-cut")
    run = config(tmp_path / "run", scenes, sampling="hardest", in_batch_pairs=16, max_steps=2, epoch_batches=2)
    run.other_cuts = [cut]
    train(run)
    ckpt = torch.load(tmp_path / "run" / "best.pt", weights_only=True)
    metadata = model_metadata(ckpt, from_architecture(ckpt["config"]["architecture"]))
    assert metadata["training_other_cuts"] == ["astronaut-cut"]


@pytest.mark.parametrize(
    "problem, message",
    [("support", "--other-cuts: .*cut at support 12.0, the scenes at 9.0"), ("keypoints", "--other-cuts: .*none of")],
)
def test_other_cuts_that_do_not_fit_are_refused_before_training(tmp_path, scenes, problem, message):
    if problem == "support":
        cut = other_cut(scenes[0][0], tmp_path / "cut", support=12.0)
    else:
        cut = other_cut(scenes[1], tmp_path / "cut")  # the validation scene's keypoints: not a training scene's
    run = config(tmp_path / "run", scenes, max_steps=1)
    run.other_cuts = [cut]
    with pytest.raises(ValueError, match=message):
        train(run)
    assert not (tmp_path / "run" / "last.pt").exists()
