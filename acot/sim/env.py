"""SimEnv: one robosuite task behind a small, seedable interface, shared by collection and evaluation.

    env = SimEnv("lift", RenderProfile(image_height=64, image_width=64))
    obs = env.reset(seed=0)
    obs, reward, done, info = env.step(action)   # action: [7] in [-1, 1]
    env.is_success()

Action: robosuite 1.5's BASIC composite controller for the Panda, i.e. OSC_POSE with delta
inputs: [dx, dy, dz] (1.0 = 5 cm), [dax, day, daz] axis-angle (1.0 = 0.5 rad), gripper
(-1 open, +1 close).

Observation (numpy arrays, robosuite key names so files read like robomimic's):
    agentview_image, robot0_eye_in_hand_image   uint8 [H, W, 3], upright (row 0 = top)
    robot0_eef_pos [3], robot0_eef_quat [4] (xyzw), robot0_gripper_qpos [2], robot0_joint_pos [7]
    object [D_obj]   robosuite's "object-state" (object poses relative to the gripper), named
                     "object" as in robomimic's datasets
    object_offsets [3 * MAX_OBJECTS]  position of each object the task moves minus the gripper's (world
                     frame, m; TaskSpec.object_keys), zeros in unused slots so every task has one width:
                     the privileged training target of the `sim` recipe's conditioning (model.conditioning)
    object_positions [3 * MAX_OBJECTS]  the same objects' world positions (m), zeros in unused slots: the
                     second half of that target, which a fixed camera maps to pixels directly

An episode ends (done) on success or after the task's max_steps; robosuite's own horizon
is disabled so stepping past it never raises.
"""

from __future__ import annotations

import functools
import importlib.metadata
import logging
from typing import Any

import numpy as np

from acot.sim.render import RenderProfile, apply_render_profile, configure_gl_backend
from acot.sim.tasks import MAX_OBJECTS, TaskSpec, get_task

CAMERAS = ("agentview", "robot0_eye_in_hand")
ACTION_DIM = 7
CONTROL_FREQ = 20
ROBOT = "Panda"
# robosuite observation key -> our key (low-dimensional part of the observation).
LOW_DIM_KEYS = {
    "robot0_eef_pos": "robot0_eef_pos",
    "robot0_eef_quat": "robot0_eef_quat",
    "robot0_gripper_qpos": "robot0_gripper_qpos",
    "robot0_joint_pos": "robot0_joint_pos",
    "object-state": "object",
}

Obs = dict[str, np.ndarray]


def image_key(camera: str) -> str:
    return f"{camera}_image"


class SimEnv:
    """A robosuite task with the benchmark's controller, cameras and render profile.

    Args:
        task: a TaskSpec or a task name from acot.sim.tasks.TASKS.
        render: camera size and renderer settings (the default is the fast profile).
        cameras: robosuite camera names; () gives a state-only env with no rendering at all.
        model_seed: seeds the scene parameters robosuite samples when it builds the model.
    """

    def __init__(
        self,
        task: TaskSpec | str,
        render: RenderProfile | None = None,
        cameras: tuple[str, ...] = CAMERAS,
        model_seed: int = 0,
    ) -> None:
        self.task = get_task(task) if isinstance(task, str) else task
        self.render = render if render is not None else RenderProfile()
        self.cameras = tuple(cameras)
        self._env_kwargs = robosuite_kwargs(self.task, self.render, self.cameras)
        self.model_seed = model_seed
        # robosuite draws some model parameters at construction (Lift's cube size) from the
        # global np.random: seeding it makes every instance -- every worker -- the same scene.
        np.random.seed(model_seed)
        self._env = _make_robosuite_env(self.task.env_name, self._env_kwargs, self.render)
        self._t = 0
        self._raw: dict[str, np.ndarray] | None = None

    # -- the interface ------------------------------------------------------------------------

    @property
    def instruction(self) -> str:
        return self.task.instruction

    @property
    def max_steps(self) -> int:
        return self.task.max_steps

    @property
    def robosuite_env(self) -> Any:
        """The wrapped robosuite env, for privileged state (scripted experts, debugging)."""
        return self._env

    def reset(self, seed: int) -> Obs:
        """Starts an episode; the same seed gives the same initial scene."""
        # robosuite's placement samplers and init noise draw from the global np.random.
        np.random.seed(seed)
        self._t = 0
        self._env.reset()
        # robosuite fills some observables from a cache that a later sensor of the same pass
        # writes (PickPlace's can-to-gripper pose reads all zeros after reset): read again.
        self._raw = self._env._get_observations(force_update=True)
        return self._format(self._raw)

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, dict[str, Any]]:
        self._require_reset()
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,) or not np.all(np.isfinite(action)):
            raise ValueError(
                f"action must be {ACTION_DIM} finite numbers, got shape {action.shape}: {action}"
            )
        self._raw, reward, _, _ = self._env.step(action)
        self._t += 1
        success = self.is_success()
        done = success or self._t >= self.task.max_steps
        return self._format(self._raw), float(reward), done, {"success": success, "step": self._t}

    def is_success(self) -> bool:
        # robomimic and LIBERO call this private method too; robosuite has no public one.
        return bool(self._env._check_success())

    def privileged_state(self) -> dict[str, np.ndarray]:
        """Every low-dimensional robosuite observable of the current step (object poses, ...)."""
        self._require_reset()
        return {k: v for k, v in self._raw.items() if not k.endswith("_image")}

    def env_args(self) -> dict[str, Any]:
        return env_args(self.task, self.render, self.cameras, self.model_seed)

    def close(self) -> None:
        self._env.close()

    def __enter__(self) -> SimEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- internals ----------------------------------------------------------------------------

    def _require_reset(self) -> None:
        if self._raw is None:
            raise RuntimeError("SimEnv: call reset(seed) before step() or privileged_state()")

    def _format(self, raw: dict[str, np.ndarray]) -> Obs:
        obs = {image_key(c): np.ascontiguousarray(raw[image_key(c)]) for c in self.cameras}
        obs.update({ours: np.array(raw[theirs]) for theirs, ours in LOW_DIM_KEYS.items()})
        positions = np.zeros((MAX_OBJECTS, 3))
        for slot, key in enumerate(self.task.object_keys):
            positions[slot] = raw[key]
        used = np.arange(MAX_OBJECTS)[:, None] < len(self.task.object_keys)
        obs["object_offsets"] = np.where(used, positions - raw["robot0_eef_pos"], 0.0).reshape(-1)
        obs["object_positions"] = positions.reshape(-1)
        return obs


def robosuite_kwargs(task: TaskSpec, render: RenderProfile, cameras: tuple[str, ...]) -> dict[str, Any]:
    """The robosuite constructor arguments of a task (the controller config is added at creation)."""
    use_cameras = len(cameras) > 0
    return {
        "robots": ROBOT,
        "has_renderer": False,
        "has_offscreen_renderer": use_cameras,
        "use_camera_obs": use_cameras,
        "camera_names": list(cameras),
        "camera_heights": render.image_height,
        "camera_widths": render.image_width,
        "control_freq": CONTROL_FREQ,
        "reward_shaping": False,
        # SimEnv ends episodes itself (success or max_steps).
        "ignore_done": True,
        "horizon": task.max_steps,
        # A hard reset rebuilds the whole MuJoCo model, far slower than a soft one (docs/performance.md).
        "hard_reset": False,
        **task.env_kwargs,
    }


def env_args(
    task: TaskSpec, render: RenderProfile, cameras: tuple[str, ...] = CAMERAS, model_seed: int = 0
) -> dict[str, Any]:
    """robomimic-style env metadata (JSON-serialisable), without building the env."""
    return {
        "env_name": task.env_name,
        "type": 1,  # robomimic's EnvType.ROBOSUITE_TYPE
        "env_version": importlib.metadata.version("robosuite"),
        "env_kwargs": robosuite_kwargs(task, render, tuple(cameras)),
        "controller": "BASIC",
        "model_seed": model_seed,
        "task": task.name,
        "render_profile": render.to_dict(),
    }


class _DropAbsentParts(logging.Filter):
    """robosuite's BASIC composite controller names a base and legs; for a Panda, which has neither, every env
    built warns twice that it skips them (a large share of a suite rollout's log lines; docs/performance.md).
    Only those two are dropped."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "but the robot does not have this component" not in record.getMessage()


ROBOSUITE_LOGGER = "robosuite_logs"  # robosuite.utils.log_utils.DefaultLogger's name


def _quiet_robosuite() -> None:
    logger = logging.getLogger(ROBOSUITE_LOGGER)
    if not any(isinstance(f, _DropAbsentParts) for f in logger.filters):
        logger.addFilter(_DropAbsentParts())


def _make_robosuite_env(env_name: str, kwargs: dict[str, Any], render: RenderProfile) -> Any:
    configure_gl_backend(render)
    # Imported here, not at module level: MUJOCO_GL has to be set before robosuite loads.
    import robosuite
    from robosuite import macros

    _quiet_robosuite()

    # Upright images (row 0 = top), so neither the dataset nor the policy has to flip them.
    macros.IMAGE_CONVENTION = "opencv"
    controller = robosuite.load_composite_controller_config(controller="BASIC", robot=kwargs["robots"])
    env = robosuite.make(env_name, controller_configs=controller, **kwargs)
    # robosuite builds its model in __init__, before any processor can be installed, so the
    # profile is applied by rebuilding the simulation once from the processed XML.
    env.set_xml_processor(functools.partial(apply_render_profile, profile=render))
    env.reset_from_xml_string(env.model.get_xml())
    return env
