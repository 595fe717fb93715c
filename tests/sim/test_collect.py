"""Collection: config validation, seeding, one in-process episode, and a 2-worker Ray run."""

import dataclasses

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
        ({"miss_fraction": 1.5}, "miss_fraction=1.5"),
        ({"miss_distance": (0.05, 0.02)}, "miss_distance"),
        ({"miss_distance": (0.0, 0.02)}, "miss_distance"),
        ({"miss_distance": (0.03,)}, r"give \[min, max\]"),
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


def test_missed_grasps_are_drawn_by_seed_without_changing_the_episode_seeds():
    plain = episode_jobs(CollectConfig(tasks=("lift",), episodes_per_task=200, seed=3))
    cfg = CollectConfig(
        tasks=("lift",), episodes_per_task=200, seed=3, miss_fraction=0.3, miss_distance=(0.02, 0.04)
    )
    missed = episode_jobs(cfg)
    assert all(j.miss_offset is None for j in plain) and missed == episode_jobs(cfg)
    assert [(j.seed, j.noise_seed) for j in missed] == [(j.seed, j.noise_seed) for j in plain]
    offsets = np.array([j.miss_offset for j in missed if j.miss_offset is not None])
    assert 40 <= len(offsets) <= 80  # 30% of 200, give or take the draw
    distance = np.linalg.norm(offsets[:, :2], axis=1)
    assert np.all((distance >= 0.02) & (distance <= 0.04)) and np.all(offsets[:, 2] == 0)
    assert np.ptp(np.arctan2(offsets[:, 1], offsets[:, 0])) > 5  # directions all around the object


def test_missed_grasp_episode_shows_the_recovery(lift_env):
    job = EpisodeJob("lift", 0, seed=11, noise_seed=12, noise_scale=0.1)
    plain = run_episode(lift_env, job)
    missed = run_episode(lift_env, dataclasses.replace(job, miss_offset=(0.0, 0.035, 0.0)))
    assert plain.success and missed.success and missed.steps > plain.steps + 15
    q = missed.obs["robot0_gripper_qpos"]
    width = q[:, 0] - q[:, 1]
    # The decoy closed the fingers well past a cube's width (4 cm): it missed; the expert's labels
    # said open at those frames, then closed once, on the cube.
    missed_at = np.flatnonzero(width < 0.02)
    assert len(missed_at) > 0 and np.all(missed.actions[missed_at, 6] == -1.0)
    closes = np.flatnonzero(np.diff(missed.actions[:, 6]) > 0)
    assert len(closes) == 1 and closes[0] > missed_at[-1]
    # Labels are the expert's from the first step (the decoy only executes): the first is the plain run's.
    np.testing.assert_array_equal(missed.actions[0], plain.actions[0])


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
