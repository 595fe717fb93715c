"""The loop in one process: it learns, and a run interrupted by an injected fault resumes to the same result."""

from __future__ import annotations

import json

import pytest

from acot.train.loop import RESULT_FILE, Dist, InjectedFault, train
from acot.train.tracking import read_history


def test_loss_decreases_on_a_fixed_batch_stream(tmp_path, make_job):
    job = make_job(
        tmp_path, steps=40, log_every=10, eval_every=40, noise_draws=4, optim={"lr": 1e-3, "warmup_steps": 3}
    )
    result = train(job, Dist())
    history = read_history(tmp_path)
    losses = [v for _, v in history["loss"]]
    assert result["step"] == 40 and len(losses) == 4
    assert losses[-1] < 0.85 * losses[0]
    assert {"val/loss", "val/action_mse", "val/gripper_accuracy", "val/camera_reliance"} <= history.keys()
    assert 0 <= history["val/gripper_accuracy"][-1][1] <= 1


def test_fault_then_rerun_resumes_to_the_uninterrupted_result(tmp_path, make_job):
    reference = train(make_job(tmp_path / "ref"), Dist())
    job = make_job(tmp_path / "faulty", fail_at_step=5)
    with pytest.raises(InjectedFault):
        train(job, Dist())
    resumed = train(job, Dist())  # the same command again: resumes from step 3, does not fail again
    assert resumed["resumes"] == 1 and resumed["steps_this_attempt"] == 3
    assert resumed["step"] == reference["step"] == 6
    assert resumed["loss"] == pytest.approx(reference["loss"], abs=1e-4)
    assert json.loads((tmp_path / "faulty" / RESULT_FILE).read_text())["step"] == 6
    again = train(job, Dist())  # a finished run: nothing left to train
    assert again["steps_this_attempt"] == 0 and again["step"] == 6
