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


def test_environment_state_conditioning_trains_and_is_reported(tmp_path, spec):
    """model.conditioning end to end: dataset column -> statistics -> normalised batch extra -> loss ->
    metrics; and a dataset without the column is refused with the fix."""
    import dataclasses

    from acot.configs import from_dict
    from acot.data.spec import DatasetSpec, FeatureMap
    from acot.model.config import ConditioningConfig, model_config_from_dict
    from acot.train.loop import TrainJob
    from tests.data.lerobot_fixtures import make_lerobot_dataset
    from tests.train.conftest import MODEL, SPEC, env_state_dataset, train_config

    env_spec, root, stats = env_state_dataset(tmp_path, length=30)
    model = dataclasses.replace(
        model_config_from_dict(MODEL), conditioning=ConditioningConfig(kind="object_state", env_state_dim=3)
    )
    job = TrainJob(
        train_config(steps=30, log_every=10, eval_every=30, optim={"lr": 1e-3, "warmup_steps": 3}),
        model,
        env_spec,
        root,
        stats,
        tmp_path / "run",
    )
    result = train(job, Dist())
    history = read_history(tmp_path / "run")
    aux = [v for _, v in history["aux"]]
    assert result["step"] == 30 and len(aux) == 3 and result["aux"] == aux[-1]
    assert aux[-1] < 0.9 * aux[0]  # it is being fitted
    assert "val/aux" in history

    plain_spec = from_dict(DatasetSpec, SPEC)
    assert isinstance(plain_spec.features, FeatureMap) and not plain_spec.features.env_state_keys
    plain_root = make_lerobot_dataset(tmp_path / "plain", plain_spec, num_episodes=4, length=30)
    bad = dataclasses.replace(job, dataset=plain_root, spec=plain_spec, run_dir=tmp_path / "bad")
    with pytest.raises(ValueError, match="env_state_keys"):
        train(bad, Dist())


def test_the_sim_recipes_feeds_resume_to_the_uninterrupted_result(tmp_path, spec):
    """object_state with feed noise (the `sim` recipe's conditioning: keypoints and the environment-state
    feed): the feed noise is a keyed draw of the batch, so a rerun after a fault reaches the uninterrupted
    run's loss."""
    import dataclasses

    from acot.model.config import ConditioningConfig, model_config_from_dict
    from acot.train.loop import TrainJob
    from tests.train.conftest import MODEL, env_state_dataset, train_config

    env_spec, root, stats = env_state_dataset(tmp_path, length=30)
    model = dataclasses.replace(
        model_config_from_dict(MODEL),
        conditioning=ConditioningConfig(kind="object_state", env_state_dim=3, feed_noise=0.4, keypoints=4),
    )

    def job(run: str, **changes) -> TrainJob:
        return TrainJob(train_config(**changes), model, env_spec, root, stats, tmp_path / run)

    reference = train(job("ref"), Dist())
    with pytest.raises(InjectedFault):
        train(job("faulty", fail_at_step=5), Dist())
    resumed = train(job("faulty", fail_at_step=5), Dist())
    assert resumed["resumes"] == 1 and resumed["step"] == reference["step"] == 6
    assert resumed["loss"] == pytest.approx(reference["loss"], abs=1e-4)


def test_a_pruning_hook_stops_every_rank_at_the_step_it_says(tmp_path, make_job):
    """The hook sees each validation row (rank 0); its True ends the run there, before train.steps."""
    import dataclasses

    seen = []

    def hook(step, metrics):
        seen.append((step, sorted(k for k in metrics if k.startswith("val/"))))
        return step >= 3

    job = dataclasses.replace(make_job(tmp_path), pruning=hook)  # eval_every=3, steps=6
    result = train(job, Dist())
    assert result["pruned_at_step"] == 3 and result["step"] == 3
    assert [s for s, _ in seen] == [3] and "val/loss" in seen[0][1]
    assert train(make_job(tmp_path / "plain"), Dist())["pruned_at_step"] is None


def test_a_diverged_loss_stops_the_run(tmp_path, make_job, monkeypatch):
    from acot.train import loop

    real = loop.train_step

    def diverging(state, micro, **kw):
        out = real(state, micro, **kw)
        return {**out, "loss": float("nan")} if state.step >= 2 else out

    monkeypatch.setattr(loop, "train_step", diverging)
    with pytest.raises(loop.NonFiniteLoss, match="loss nan at step 2"):
        train(make_job(tmp_path), Dist())
