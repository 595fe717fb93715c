"""SimEnv on a real robosuite Lift at 32x32 (one env shared by the module: creation takes seconds)."""

import json
import logging

import numpy as np
import pytest

from acot.sim.env import ACTION_DIM, ROBOSUITE_LOGGER, SimEnv
from acot.sim.render import RenderProfile, configure_gl_backend
from acot.sim.tasks import TASKS, TaskSpec, get_task


@pytest.fixture
def env(lift_env):
    return lift_env


def test_observation_layout(env):
    obs = env.reset(seed=0)
    for cam in ("agentview_image", "robot0_eye_in_hand_image"):
        assert obs[cam].shape == (32, 32, 3) and obs[cam].dtype == np.uint8
    shapes = {k: v.shape for k, v in obs.items() if not k.endswith("_image")}
    assert shapes == {
        "robot0_eef_pos": (3,),
        "robot0_eef_quat": (4,),
        "robot0_gripper_qpos": (2,),
        "robot0_joint_pos": (7,),
        "object": (10,),
        "object_offsets": (6,),
        "object_positions": (6,),
    }
    # the cube minus the gripper (robosuite's gripper_to_cube_pos), then an unused slot
    state = env.privileged_state()
    np.testing.assert_allclose(obs["object_offsets"][:3], state["cube_pos"] - state["robot0_eef_pos"])
    np.testing.assert_allclose(obs["object_offsets"][:3], state["gripper_to_cube_pos"], atol=1e-9)
    np.testing.assert_array_equal(obs["object_offsets"][3:], 0.0)
    np.testing.assert_allclose(obs["object_positions"][:3], state["cube_pos"])
    np.testing.assert_array_equal(obs["object_positions"][3:], 0.0)


def test_images_are_upright(env):
    obs = env.reset(seed=1)
    # MuJoCo's own buffer is bottom-up (OpenGL); the env must hand out the flipped, upright frame.
    raw = env.robosuite_env.sim.render(camera_name="agentview", width=32, height=32)
    np.testing.assert_array_equal(obs["agentview_image"], raw[::-1])


def test_reset_is_seeded(env):
    a = env.reset(seed=7)["object"]
    np.random.seed(12345)  # unrelated global draws in between must not matter
    np.random.rand(10)
    b = env.reset(seed=7)["object"]
    c = env.reset(seed=8)["object"]
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a[:3], c[:3])


def test_step_and_time_limit(env):
    obs0 = env.reset(seed=0)
    up = np.array([0, 0, 1.0, 0, 0, 0, -1.0])
    dones = []
    for t in range(env.max_steps):
        obs, reward, done, info = env.step(up if t < 4 else np.zeros(ACTION_DIM))
        dones.append(done)
        assert info["success"] is False and reward == 0.0
        if t == 3:
            assert obs["robot0_eef_pos"][2] > obs0["robot0_eef_pos"][2] + 0.02  # +z moves up
    assert dones == [False] * (env.max_steps - 1) + [True]
    assert info["step"] == env.max_steps
    assert not env.is_success()


def test_bad_action_is_rejected(env):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="7 finite"):
        env.step(np.zeros(ACTION_DIM - 1))
    with pytest.raises(ValueError, match="7 finite"):
        env.step(np.full(ACTION_DIM, np.nan))


def test_env_args_roundtrip_json(env):
    args = json.loads(json.dumps(env.env_args()))
    assert args["env_name"] == "Lift" and args["type"] == 1 and args["model_seed"] == 0
    assert args["env_kwargs"]["camera_heights"] == 32 and args["env_kwargs"]["hard_reset"] is False
    assert args["render_profile"]["reflections"] is False


def test_profile_reaches_the_compiled_model(env):
    model = env.robosuite_env.sim.model._model
    assert model.vis.quality.offsamples == 0
    assert np.all(model.mat_reflectance == 0)
    # Stock robosuite Lift has ~182k mesh faces, ~168k of them in visual-only meshes.
    assert model.mesh_facenum.sum() < 80_000


def test_gl_backend_cannot_change_after_import(env):
    with pytest.raises(ValueError, match="MUJOCO_GL"):
        configure_gl_backend(RenderProfile(gl_backend="osmesa"))


def test_task_registry():
    assert set(TASKS) == {"lift", "stack", "pick_place_can"}
    assert get_task("stack").env_name == "Stack"
    with pytest.raises(ValueError, match="did you mean 'lift'"):
        get_task("lfit")
    with pytest.raises(ValueError, match="lower-case"):
        TaskSpec("Lift", "Lift", "x", max_steps=1)
    with pytest.raises(ValueError, match="MAX_OBJECTS"):
        TaskSpec("lift", "Lift", "x", max_steps=1, object_keys=("a_pos", "b_pos", "c_pos"))


def test_a_second_instance_builds_the_same_scene(env, profile32):
    # robosuite samples Lift's cube size from np.random when it builds the model.
    np.random.seed(999)
    with SimEnv("lift", profile32, cameras=()) as other:
        with pytest.raises(RuntimeError, match="reset"):
            other.step(np.zeros(ACTION_DIM))
        np.testing.assert_array_equal(
            other.robosuite_env.sim.model.geom_size, env.robosuite_env.sim.model.geom_size
        )
        np.testing.assert_array_equal(other.reset(seed=3)["object"], env.reset(seed=3)["object"])


def test_building_an_env_drops_only_robosuites_absent_part_warnings(profile32):
    """Each env built warned that the Panda has no base and no legs (hundreds of lines per rollout log)."""
    logger = logging.getLogger(ROBOSUITE_LOGGER)
    seen: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record):
            seen.append(record.getMessage())

    handler = Keep(level=logging.DEBUG)
    logger.addHandler(handler)
    try:
        with SimEnv("lift", profile32, cameras=()):
            pass
        logger.warning("an unrelated robosuite warning")
    finally:
        logger.removeHandler(handler)
    assert not [m for m in seen if "does not have this component" in m]
    assert "an unrelated robosuite warning" in seen
