"""Collection: config validation, seeding, one in-process episode, and a 2-worker Ray run."""

import numpy as np
import pytest

from acot.data.raw_hdf5 import read_demo_file
from acot.sim.collect import CollectConfig, EpisodeJob, collect, episode_jobs, run_episode
from acot.sim.render import RenderProfile


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"tasks": ()}, "empty"),
        ({"tasks": "lift"}, "list of task names"),
        ({"tasks": ("lfit",)}, "did you mean 'lift'"),
        ({"tasks": ("lift", "lift")}, "twice"),
        ({"episodes_per_task": 0}, "episodes_per_task"),
        ({"workers": 0}, "workers"),
        ({"noise_scale": -0.1}, "noise_scale"),
        ({"seed": -1}, "seed"),
        ({"grasp_yaw": "turn"}, "grasp_yaw='turn': choose one of"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        CollectConfig(**kwargs)


def test_config_accepts_plain_containers():
    cfg = CollectConfig(tasks=["lift"], render={"image_height": 32, "image_width": 32})
    assert cfg.tasks == ("lift",) and cfg.render == RenderProfile(32, 32)


def test_episode_seeds_are_stable_and_distinct():
    cfg = CollectConfig(tasks=("lift", "stack"), episodes_per_task=20, seed=3)
    jobs = episode_jobs(cfg)
    assert jobs == episode_jobs(cfg)
    assert [j.task for j in jobs] == ["lift"] * 20 + ["stack"] * 20
    seeds = {j.seed for j in jobs} | {j.noise_seed for j in jobs}
    assert len(seeds) == 80 and all(0 <= s < 2**32 for s in seeds)
    assert episode_jobs(CollectConfig(tasks=("lift",), episodes_per_task=20, seed=4))[0].seed != jobs[0].seed
    # A task's seeds do not depend on which other tasks are collected with it.
    assert episode_jobs(CollectConfig(tasks=("stack",), episodes_per_task=20, seed=3)) == jobs[20:]


def test_run_episode_records_clean_actions(lift_env):
    job = EpisodeJob("lift", episode=0, seed=11, noise_seed=12, noise_scale=0.2)
    result = run_episode(lift_env, job)
    assert result.success and result.steps == len(result.actions)
    assert result.dones.tolist() == [0] * (result.steps - 1) + [1] and result.rewards[-1] == 1.0
    assert {k: v.shape[0] for k, v in result.obs.items()} == dict.fromkeys(result.obs, result.steps)
    assert result.obs["agentview_image"].shape == (result.steps, 32, 32, 3)
    again = run_episode(lift_env, job)
    np.testing.assert_array_equal(again.actions, result.actions)
    np.testing.assert_array_equal(again.obs["agentview_image"], result.obs["agentview_image"])
    # Executed actions were noisy: the scene evolves differently from a noise-free run.
    clean = run_episode(lift_env, EpisodeJob("lift", 0, seed=11, noise_seed=12, noise_scale=0.0))
    np.testing.assert_array_equal(clean.obs["object"][0], result.obs["object"][0])
    assert not np.allclose(clean.obs["robot0_eef_pos"][5], result.obs["robot0_eef_pos"][5])


@pytest.mark.slow
def test_collect_with_two_ray_workers(tmp_path):
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        render = RenderProfile(32, 32, mesh_cache_dir=tmp_path / "meshes")
        cfg = CollectConfig(tasks=("lift",), episodes_per_task=3, seed=5, workers=2, render=render)
        with pytest.raises(ValueError, match="2 CPUs"):
            collect(CollectConfig(**{**cfg.__dict__, "workers": 3}), tmp_path / "too_many")
        report = collect(cfg, tmp_path / "a")
        # One worker finishes episodes in another order; the files must not change.
        collect(CollectConfig(**{**cfg.__dict__, "workers": 1}), tmp_path / "b")
    finally:
        ray.shutdown()
    lift = report["tasks"]["lift"]
    assert (
        lift["episodes"] == 3 and lift["successes"] + lift["failures"] == 3 and lift["success_rate"] >= 2 / 3
    )
    assert sorted(p.name for p in (tmp_path / "a").iterdir()) == ["lift.hdf5"]
    a, b = read_demo_file(tmp_path / "a" / "lift.hdf5"), read_demo_file(tmp_path / "b" / "lift.hdf5")
    assert a.language_instruction == "lift the red cube" and len(a) == lift["successes"]
    assert a.env_args["env_kwargs"]["camera_heights"] == 32 and a.attrs["total"] > 0
    assert (tmp_path / "a" / "lift.hdf5").read_bytes() == (tmp_path / "b" / "lift.hdf5").read_bytes()
    for ea, eb in zip(a.episodes(), b.episodes(), strict=True):
        assert ea.attrs == eb.attrs
        np.testing.assert_array_equal(ea.actions, eb.actions)
        np.testing.assert_array_equal(ea.obs["robot0_eye_in_hand_image"], eb.obs["robot0_eye_in_hand_image"])
