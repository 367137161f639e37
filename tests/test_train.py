import numpy as np
import pytest
import torch

from train.train import TrainConfig, train


@pytest.mark.slow
def test_short_training_lowers_loss_and_resumes(tmp_path):
    config = TrainConfig(out=str(tmp_path), minutes=30, max_steps=150, val_minutes=100, threads=2, val_keypoints=200)
    state = train(config)
    losses = [loss for _, loss in state["loss"]]
    assert state["step"] == 150 and len(losses) == 3
    assert losses[-1] < 0.8 * losses[0]
    assert (tmp_path / "best.pt").exists() and len(state["history"]) == 2
    # Resume: the step counter, optimiser and history continue from the checkpoint.
    resumed = train(
        TrainConfig(out=str(tmp_path), minutes=30, max_steps=170, val_minutes=100, threads=2, val_keypoints=200)
    )
    assert resumed["step"] == 170 and resumed["history"][:2] == state["history"]
    ckpt = torch.load(tmp_path / "last.pt", weights_only=False)
    assert ckpt["state"]["step"] == 170 and np.isfinite(ckpt["state"]["best_score"])
