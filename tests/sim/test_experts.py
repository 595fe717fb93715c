"""Scripted experts: geometry helpers, and full episodes on the real tasks (no cameras)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from acot.sim.env import SimEnv
from acot.sim.experts import MissedGrasp, make_expert, square_grasp_yaw, top_down, yaw_of


def test_top_down_points_the_gripper_down():
    for yaw in (-2.0, 0.0, 0.7):
        r = top_down(yaw)
        np.testing.assert_allclose(r.apply([0, 0, 1]), [0, 0, -1], atol=1e-12)
        assert yaw_of(r.as_quat()) == pytest.approx(yaw)


@pytest.mark.parametrize("object_yaw", [0.1, 0.1 + np.pi / 2, 0.1 - np.pi, 0.7, -0.7])
def test_square_grasp_yaw_turns_at_most_45_degrees(object_yaw):
    gripper = top_down(0.0).as_quat()
    cube = Rotation.from_euler("z", object_yaw).as_quat()
    yaw = square_grasp_yaw(gripper, cube)
    assert abs(yaw) <= np.pi / 4 + 1e-9
    # Aligned with the cube's faces: a multiple of 90 degrees away from the cube's yaw.
    quarter_turns = (object_yaw - yaw) / (np.pi / 2)
    assert quarter_turns == pytest.approx(round(quarter_turns), abs=1e-9)


def test_unknown_task_has_no_expert():
    with pytest.raises(ValueError, match="no scripted expert"):
        make_expert("open_door")
    with pytest.raises(ValueError, match="grasp_yaw='aligned': choose one of"):
        make_expert("lift", grasp_yaw="aligned")


def run(env, seed, noise, grasp_yaw="keep"):
    expert = make_expert(env.task.name, grasp_yaw)
    obs = env.reset(seed)
    # Object poses relative to the gripper are filled in from the very first frame.
    assert np.count_nonzero(obs["object"]) > len(obs["object"]) // 2
    expert.reset(env)
    rng = np.random.default_rng(seed)
    done, actions = False, []
    while not done:
        action = expert.act(env)
        actions.append(action)
        noisy = action + np.r_[noise * rng.standard_normal(6), 0.0]
        _, _, done, info = env.step(np.clip(noisy, -1, 1))
    return info, np.asarray(actions)


@pytest.mark.parametrize(
    "task, grasp_yaw", [("lift", "keep"), ("lift", "align"), ("stack", "keep"), ("pick_place_can", "keep")]
)
def test_expert_solves_task_under_noise(task, grasp_yaw, profile32):
    with SimEnv(task, profile32, cameras=()) as env:
        for seed in range(2):
            info, actions = run(env, seed, noise=0.1, grasp_yaw=grasp_yaw)
            assert info["success"], f"{task} seed {seed} failed after {info['step']} steps"
            assert info["step"] < env.max_steps
            assert np.all(np.abs(actions) <= 1.0)
            assert set(np.unique(actions[:, 6])) <= {-1.0, 1.0}


def test_keep_grasps_at_the_starting_yaw_and_align_turns_to_the_cube(profile32):
    """Without noise, `keep` commands no yaw turn at all; `align` turns until the fingers face the cube."""
    turned = []
    with SimEnv("lift", profile32, cameras=()) as env:
        for seed in range(3):
            _, kept = run(env, seed, noise=0.0, grasp_yaw="keep")
            np.testing.assert_allclose(kept[:, 5], 0.0, atol=0.05)
            _, aligned = run(env, seed, noise=0.0, grasp_yaw="align")
            state = env.privileged_state()
            # Aligned: the gripper's yaw is a multiple of 90 degrees from the cube's when it lifts.
            turns = (yaw_of(state["cube_quat"]) - yaw_of(state["robot0_eef_quat"])) / (np.pi / 2)
            assert turns == pytest.approx(round(turns), abs=0.05)
            turned.append(np.abs(aligned[:, 5]).max())
    assert max(turned) > 0.2  # the cubes lie at random yaws: some needed a turn


def test_planning_again_leaves_the_can_target_where_it_was(profile32):
    """The can expert shifts its drop point inside the bin; that once moved robosuite's own target with it,
    so every replan (after a slipped grasp or a missed one) dropped the can further off."""
    with SimEnv("pick_place_can", profile32, cameras=()) as env:
        env.reset(0)
        rs = env.robosuite_env
        before = np.array(rs.target_bin_placements[rs.object_id])
        expert = make_expert("pick_place_can")
        for _ in range(3):
            expert.reset(env)
        np.testing.assert_array_equal(rs.target_bin_placements[rs.object_id], before)


def test_missed_grasp_hands_over_once_the_fingers_stop(profile32):
    with SimEnv("lift", profile32, cameras=()) as env:
        env.reset(3)
        demo = MissedGrasp(make_expert("lift"), make_expert("lift"), np.array([0.035, 0.0, 0.0]))
        demo.reset(env)
        stages, lateral = [], []
        for _ in range(80):
            label, executed = demo.act(env)
            stages.append(demo.stage)
            state = env.privileged_state()
            lateral.append(np.linalg.norm((state["cube_pos"] - state["robot0_eef_pos"])[:2]))
            if demo.stage == "squeeze":
                np.testing.assert_array_equal(executed, [0, 0, 0, 0, 0, 0, 1.0])
            if demo.stage == "expert":
                np.testing.assert_array_equal(executed, label)
            env.step(executed)
        # decoy, then a few squeezing steps, then the expert for good
        runs = [s for i, s in enumerate(stages) if i == 0 or stages[i - 1] != s]
        assert runs == ["decoy", "squeeze", "expert"]
        assert 1 <= stages.count("squeeze") <= MissedGrasp.MAX_SQUEEZE + 1
        # The decoy aimed at the shifted cube: it closed beside the real one.
        assert lateral[stages.index("expert")] > 0.025
