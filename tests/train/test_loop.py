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


@pytest.mark.parametrize(
    "aux_cfg",
    [{"kind": "env_state"}, {"kind": "env_state_token", "teacher_forcing": 0.5}],
    ids=lambda a: a["kind"],
)
def test_auxiliary_environment_state_target_trains_and_is_reported(tmp_path, spec, aux_cfg):
    """model.aux end to end: dataset column -> statistics -> normalised target -> loss -> metrics; teacher
    forcing draws its keyed share of the training samples and none of the validation ones; and a dataset
    without the column is refused with the fix."""
    import dataclasses

    from acot.configs import from_dict
    from acot.data.spec import DatasetSpec, FeatureMap
    from acot.data.stats import compute_stats, lerobot_episode_source, load_stats, save_stats
    from acot.model.config import AuxConfig, model_config_from_dict
    from acot.train.loop import TrainJob
    from tests.data.lerobot_fixtures import make_lerobot_dataset
    from tests.train.conftest import MODEL, SPEC, train_config

    features = {**SPEC["features"], "env_state_keys": ["object"], "env_state_dim": 3}
    env_spec = from_dict(DatasetSpec, {**SPEC, "features": features})
    root = make_lerobot_dataset(tmp_path / "data", env_spec, num_episodes=4, length=30)
    save_stats(compute_stats(lerobot_episode_source(root, env_spec.chunk)), tmp_path / "stats.json")
    stats = {k: {n: v.tolist() for n, v in e.items()} for k, e in load_stats(tmp_path / "stats.json").items()}
    model = dataclasses.replace(model_config_from_dict(MODEL), aux=AuxConfig(dim=3, **aux_cfg))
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
    assert aux[-1] < 0.9 * aux[0]  # it is being fitted (test_aux.py checks it can be learnt outright)
    assert "val/aux" in history
    if aux_cfg.get("teacher_forcing"):
        from acot.data.normalize import Normalizer
        from acot.train import data as D
        from acot.train.config import AugmentConfig

        table = D.EpisodeTable.load(root)
        common = dict(frame_cache=None, seed=0)
        train_set = D.ChunkDataset(
            root, env_spec, model, Normalizer.from_stats(stats), table, augment=AugmentConfig(), **common
        )
        val_set = D.ChunkDataset(
            root, env_spec, model, Normalizer.from_stats(stats), table, augment=None, **common
        )
        forced = [bool(train_set[(5, k)]["env_state_forced"]) for k in range(60)]
        assert 15 < sum(forced) < 45 and forced == [
            bool(train_set[(5, k)]["env_state_forced"]) for k in range(60)
        ]
        assert "env_state_forced" not in val_set[(5, 0)]

    plain_spec = from_dict(DatasetSpec, SPEC)
    assert isinstance(plain_spec.features, FeatureMap) and not plain_spec.features.env_state_keys
    plain_root = make_lerobot_dataset(tmp_path / "plain", plain_spec, num_episodes=4, length=30)
    bad = dataclasses.replace(job, dataset=plain_root, spec=plain_spec, run_dir=tmp_path / "bad")
    with pytest.raises(ValueError, match="env_state_keys"):
        train(bad, Dist())


def test_first_frame_inputs_train_export_and_serve(tmp_path, make_job, spec):
    """first_frame_cameras end to end in one process: the frame cache holds only stored cameras, the exported
    policy takes the derived input, and a runner for the benchmark serves it (and refuses a spec without)."""
    import dataclasses

    import numpy as np

    from acot.eval.policy_runner import PolicyRunner
    from acot.model.policy import ACoTPolicy
    from acot.model.weights import save_policy
    from acot.train.checkpoint import export_weights, latest_checkpoint

    first_spec = dataclasses.replace(
        spec, features=dataclasses.replace(spec.features, first_frame_cameras=("front",))
    )
    job = make_job(tmp_path, steps=4, eval_every=4)
    job = dataclasses.replace(
        job,
        spec=first_spec,
        model=dataclasses.replace(job.model, image_keys=first_spec.features.input_image_features),
    )
    result = train(job, Dist())
    assert result["step"] == 4
    assert sorted(p.name for p in (tmp_path / "frame_cache").glob("*.npy")) == [
        "observation.images.front.npy",
        "observation.images.wrist.npy",
    ]
    policy = ACoTPolicy(job.model)
    policy.load_state_dict(export_weights(latest_checkpoint(tmp_path / "checkpoints")))
    save_policy(tmp_path / "policy", policy, job.model, job.norm_stats)
    runner = PolicyRunner.from_dir(tmp_path / "policy", first_spec)
    assert runner.metadata["image_keys"][-1] == "observation.images.front_first"
    obs = {k: np.zeros((32, 32, 3), np.uint8) for k in first_spec.features.input_image_features}
    obs.update({"prompt": "pick", "observation.state": np.zeros(8, np.float32)})
    assert runner.infer(obs, seed=0)["actions"].shape == (6, 7)
    with pytest.raises(ValueError, match="first_frame_cameras"):
        PolicyRunner.from_dir(tmp_path / "policy", spec)


def test_the_sim_recipes_feeds_resume_to_the_uninterrupted_result(tmp_path, spec):
    """env_state_guide with feed noise and the keypoint feed (the `sim` recipe's components): the feed noise
    is a keyed draw of the batch, so a rerun after a fault reaches the uninterrupted run's loss."""
    import dataclasses

    from acot.configs import from_dict
    from acot.data.spec import DatasetSpec
    from acot.data.stats import compute_stats, lerobot_episode_source, load_stats, save_stats
    from acot.model.config import AuxConfig, model_config_from_dict
    from acot.train.loop import TrainJob
    from tests.data.lerobot_fixtures import make_lerobot_dataset
    from tests.train.conftest import MODEL, SPEC, train_config

    features = {**SPEC["features"], "env_state_keys": ["object"], "env_state_dim": 3}
    env_spec = from_dict(DatasetSpec, {**SPEC, "features": features})
    root = make_lerobot_dataset(tmp_path / "data", env_spec, num_episodes=4, length=30)
    save_stats(compute_stats(lerobot_episode_source(root, env_spec.chunk)), tmp_path / "stats.json")
    stats = {k: {n: v.tolist() for n, v in e.items()} for k, e in load_stats(tmp_path / "stats.json").items()}
    base = model_config_from_dict(MODEL)
    model = dataclasses.replace(
        base,
        aux=AuxConfig(kind="env_state_guide", dim=3, feed_source="truth", feed_noise=0.4),
        vision=dataclasses.replace(base.vision, keypoints=4, keypoint_feed=True),
    )

    def job(run: str, **changes) -> TrainJob:
        return TrainJob(train_config(**changes), model, env_spec, root, stats, tmp_path / run)

    reference = train(job("ref"), Dist())
    with pytest.raises(InjectedFault):
        train(job("faulty", fail_at_step=5), Dist())
    resumed = train(job("faulty", fail_at_step=5), Dist())
    assert resumed["resumes"] == 1 and resumed["step"] == reference["step"] == 6
    assert resumed["loss"] == pytest.approx(reference["loss"], abs=1e-4)
