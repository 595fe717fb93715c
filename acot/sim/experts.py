"""Scripted experts for the sim tasks: phase machines over privileged simulator state.

Each expert is a list of phases (approach, descend, grasp, carry, release, ...). A phase
names a goal for the end effector (or for the grasped object, which is then moved by the
offset between the two) and a gripper command, and ends on a condition. The experts are
closed-loop: every step re-reads object poses, so when the executed action is perturbed
(DART-style noise at collection time) the expert's next action corrects it, and the
recorded clean actions demonstrate recoveries from those perturbed states
(Laskey et al., "DART: Noise Injection for Robust Imitation Learning", CoRL 2017).
A grasp that slips, or a plan that runs out without success, makes the expert plan again
from the scene as it is. `MissedGrasp` shows that recovery on purpose: a decoy executes the
first pick a few centimetres off the object, closes on nothing, and the expert's recorded
actions say what to do from there (open, go back above the object, pick again).

Under DART noise 0.1 every expert succeeds on all or nearly all seeds of its task with either
grasp yaw, so collection keeps almost every episode, and it recovers from nearly every decoy's
missed grasp (`collect.miss_fraction`, 2.5-4.5 cm off) at the cost of a longer episode; the
success counts and episode lengths are in docs/experiments/sim-log.md.

    expert = make_expert("stack")
    obs = env.reset(seed)
    expert.reset(env)
    while not done:
        obs, reward, done, info = env.step(expert.act(env))
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from acot.sim.env import SimEnv

State = dict[str, np.ndarray]

# Action units of robosuite's OSC_POSE delta controller (1.0 = 5 cm, 1.0 = 0.5 rad).
POS_UNIT = 0.05
ROT_UNIT = 0.5
OPEN, CLOSE = -1.0, 1.0
# Finger opening (sum of both finger joints) above which a closed gripper holds something.
HOLDING_WIDTH = 0.01
TABLE_CLEARANCE = 0.10  # carry height above the destination, metres


@dataclass(frozen=True)
class Phase:
    """One segment of a scripted motion.

    `goal(state)` is where the controlled point should go; `controlled` is the key of that
    point in the state ("robot0_eef_pos", or a grasped object's position key). `done(state,
    steps)` ends the phase (steps = steps spent in it). `holding` marks phases that need the
    object in hand: if the grasp is lost there the expert starts over.
    """

    name: str
    goal: Callable[[State], np.ndarray]
    gripper: float
    done: Callable[[State, int], bool]
    controlled: str = "robot0_eef_pos"
    max_speed: float = 1.0
    holding: bool = False


def finger_width(state: State) -> float:
    q = state["robot0_gripper_qpos"]
    return float(q[0] - q[1])


def yaw_of(quat_xyzw: np.ndarray) -> float:
    x_axis = Rotation.from_quat(quat_xyzw).apply([1.0, 0.0, 0.0])
    return float(np.arctan2(x_axis[1], x_axis[0]))


def top_down(yaw: float) -> Rotation:
    """Gripper pointing straight down (z axis to -z world), turned `yaw` about world z."""
    return Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)


def square_grasp_yaw(gripper_quat: np.ndarray, object_quat: np.ndarray) -> float:
    """The yaw that aligns the fingers with a square object's faces with the least turning."""
    current = yaw_of(gripper_quat)
    delta = (yaw_of(object_quat) - current + np.pi / 4) % (np.pi / 2) - np.pi / 4
    return current + delta


def keep_yaw(gripper_quat: np.ndarray, object_quat: np.ndarray) -> float:
    """Grasp with the gripper turned as it is: fingers close on a square object at whatever angle it lies."""
    return yaw_of(gripper_quat)


# How a pick turns the gripper about the vertical before it closes (`CollectConfig.grasp_yaw`). `keep` is the
# default: a 64 px policy trained on 50 demos does not learn to see a cube's rotation
# (scripts/diagnostics/vision_probe.py: the patch tower's turn estimate is barely better than "no turn"; the
# `align` policy's first yaw command did not follow the expert's), so `align` demos teach a turn it cannot
# copy and then a grasp from a pose it never reaches. Lift needs no turn and Stack rarely does (the probe's
# and the collection's figures: docs/experiments/sim-log.md).
GRASP_YAWS: dict[str, Callable[[np.ndarray, np.ndarray], float]] = {
    "keep": keep_yaw,
    "align": square_grasp_yaw,
}


def grasp_yaw_strategy(name: str) -> Callable[[np.ndarray, np.ndarray], float]:
    if name not in GRASP_YAWS:
        raise ValueError(f"grasp_yaw={name!r}: choose one of {sorted(GRASP_YAWS)}")
    return GRASP_YAWS[name]


def near(key: str, goal: Callable[[State], np.ndarray], tol: float, timeout: int):
    """A `done` condition: `key` within `tol` metres of the goal, or `timeout` steps spent."""
    return lambda s, steps: bool(np.linalg.norm(goal(s) - s[key]) < tol) or steps >= timeout


def after(n: int):
    return lambda s, steps: steps >= n


def never(s: State, steps: int) -> bool:
    """For a last phase that holds until the episode ends in success or times out."""
    return False


class ScriptedExpert(abc.ABC):
    """Runs a task's phases; subclasses only say what the phases are."""

    #: the privileged-state key of the object the task picks first (what `MissedGrasp` misses)
    pick_key: str

    #: proportional gains: commanded delta = gain * error (1.0 would aim at the goal in one step)
    pos_gain: float = 0.8
    rot_gain: float = 0.8

    def __init__(self, grasp_yaw: str = "keep"):
        self.grasp_yaw = grasp_yaw_strategy(grasp_yaw)

    def reset(self, env: SimEnv) -> None:
        self._start(env, env.privileged_state())

    def _start(self, env: SimEnv, state: State) -> None:
        self._phases = self.plan(env, state)
        self._orientation = self.orientation(state)
        self._index, self._steps = 0, 0

    @property
    def phase(self) -> str:
        return self._phases[self._index].name

    @abc.abstractmethod
    def plan(self, env: SimEnv, state: State) -> list[Phase]:
        """The phases of one episode (may capture episode constants such as targets)."""

    def orientation(self, state: State) -> Rotation:
        return top_down(yaw_of(state["robot0_eef_quat"]))

    def act(self, env: SimEnv) -> np.ndarray:
        """The clean expert action [7] for the env's current state."""
        state = env.privileged_state()
        phase = self._phases[self._index]
        done = phase.done(state, self._steps)
        lost_grasp = phase.holding and finger_width(state) < HOLDING_WIDTH
        if lost_grasp or (done and self._index + 1 == len(self._phases)):
            # The grasp slipped, or the whole plan ran without the episode ending in success
            # (say the cube toppled off the tower): plan again from the scene as it is now.
            self._start(env, state)
        elif done:
            self._index, self._steps = self._index + 1, 0
        phase = self._phases[self._index]
        self._steps += 1
        return self._command(state, phase)

    def _command(self, state: State, phase: Phase) -> np.ndarray:
        error = phase.goal(state) - state[phase.controlled]
        pos = np.clip(self.pos_gain * error / POS_UNIT, -phase.max_speed, phase.max_speed)
        current = Rotation.from_quat(state["robot0_eef_quat"])
        rot = np.clip(self.rot_gain * (self._orientation * current.inv()).as_rotvec() / ROT_UNIT, -1.0, 1.0)
        return np.concatenate([pos, rot, [phase.gripper]])


def pick_phases(obj: str, above: float = 0.08, grasp_depth: float = 0.0) -> list[Phase]:
    """Approach from above, descend, close: the common start of every task."""
    pos = f"{obj}_pos"
    hover = lambda s: s[pos] + [0.0, 0.0, above]  # noqa: E731
    grasp = lambda s: s[pos] - [0.0, 0.0, grasp_depth]  # noqa: E731
    return [
        Phase("approach", hover, OPEN, near("robot0_eef_pos", hover, 0.015, 60)),
        Phase("descend", grasp, OPEN, near("robot0_eef_pos", grasp, 0.008, 40), max_speed=0.5),
        Phase("grasp", grasp, CLOSE, after(8)),
    ]


class LiftExpert(ScriptedExpert):
    pick_key = "cube_pos"

    def plan(self, env: SimEnv, state: State) -> list[Phase]:
        lifted = state["cube_pos"] + [0.0, 0.0, 0.2]
        return [
            *pick_phases("cube"),
            Phase("lift", lambda s: lifted, CLOSE, never, controlled="cube_pos", holding=True),
        ]

    def orientation(self, state: State) -> Rotation:
        return top_down(self.grasp_yaw(state["robot0_eef_quat"], state["cube_quat"]))


class StackExpert(ScriptedExpert):
    pick_key = "cubeA_pos"

    def plan(self, env: SimEnv, state: State) -> list[Phase]:
        # cubeA (half size 2 cm) rests on cubeB (2.5 cm): centres 4.5 cm apart, dropped from +1 cm.
        above_b = lambda s: s["cubeB_pos"] + [0.0, 0.0, TABLE_CLEARANCE]  # noqa: E731
        on_b = lambda s: s["cubeB_pos"] + [0.0, 0.0, 0.055]  # noqa: E731
        return [
            *pick_phases("cubeA"),
            Phase("lift", above_b, CLOSE, near("cubeA_pos", above_b, 0.01, 80), "cubeA_pos", holding=True),
            Phase("lower", on_b, CLOSE, near("cubeA_pos", on_b, 0.006, 40), "cubeA_pos", 0.4, holding=True),
            Phase("release", on_b, OPEN, after(15), "cubeA_pos", 0.0),
        ]

    def orientation(self, state: State) -> Rotation:
        return top_down(self.grasp_yaw(state["robot0_eef_quat"], state["cubeA_quat"]))


class PickPlaceCanExpert(ScriptedExpert):
    pick_key = "Can_pos"

    def plan(self, env: SimEnv, state: State) -> list[Phase]:
        rs = env.robosuite_env
        # A copy: robosuite's array is float64 already, and shifting it in place (below) moved the env's own
        # target a few cm further with every plan, so an expert that planned again placed the can off its bin.
        target = np.array(rs.target_bin_placements[rs.object_id], dtype=np.float64)
        # The compartment centre lies at the edge of the Panda's workspace; a point 3-4 cm
        # closer to the robot is still well inside the compartment (+-10 x +-12 cm).
        target[:2] -= [0.03, 0.04]
        # High enough that the can (12 cm tall, held at its middle) clears both bins' walls.
        carry_z = target[2] + 0.2
        rise = lambda s: np.array([s["Can_pos"][0], s["Can_pos"][1], carry_z])  # noqa: E731
        over = lambda s: np.array([target[0], target[1], carry_z])  # noqa: E731
        drop = lambda s: target + [0.0, 0.0, 0.1]  # noqa: E731
        # robosuite counts the can as placed only once the gripper is > 4.2 cm away from it.
        retreat = lambda s: np.array([*s["robot0_eef_pos"][:2], carry_z])  # noqa: E731
        return [
            *pick_phases("Can", above=0.1),
            Phase("lift", rise, CLOSE, near("Can_pos", rise, 0.03, 60), "Can_pos", holding=True),
            Phase("carry", over, CLOSE, near("Can_pos", over, 0.03, 100), "Can_pos", holding=True),
            Phase("lower", drop, CLOSE, near("Can_pos", drop, 0.02, 40), "Can_pos", 0.6, holding=True),
            Phase("release", drop, OPEN, after(6), "Can_pos", 0.0),
            Phase("retreat", retreat, OPEN, after(20)),
        ]


PICK_PHASES = ("approach", "descend", "grasp")


class _ShiftedView:
    """The env as a decoy sees it: the pick target `offset` metres from where it is, all else as is."""

    def __init__(self, env: SimEnv, key: str, offset: np.ndarray) -> None:
        self._env, self._key, self._offset = env, key, offset

    def privileged_state(self) -> State:
        state = dict(self._env.privileged_state())
        state[self._key] = state[self._key] + self._offset
        return state

    def __getattr__(self, name: str):
        return getattr(self._env, name)


class MissedGrasp:
    """A demo of recovering from a missed grasp: a decoy expert, which believes the pick target lies
    `offset` ([3] metres, lateral) from where it is, executes the episode's first approach, descent and
    grasp; the gripper then keeps closing where it is until the fingers stop (on nothing, or on the
    object's edge), and from then on the expert executes, planning from that scene. The expert labels
    every step, the decoy's included: while the gripper is off the object it says move to the object
    with the gripper open, which is what a policy that misjudged the object's position needs to have
    seen, and what noise-perturbed demos almost never show (DART noise rarely makes a grasp miss).

        demo = MissedGrasp(make_expert("lift"), make_expert("lift"), np.array([0.03, 0.0, 0.0]))
        demo.reset(env)
        label, executed = demo.act(env)
    """

    #: the fingers count as stopped once their opening changes by less than this per step (metres)
    SETTLED = 5e-4
    MAX_SQUEEZE = 15  # steps

    def __init__(self, expert: ScriptedExpert, decoy: ScriptedExpert, offset: Sequence[float]) -> None:
        assert type(expert) is type(decoy), "the decoy runs the expert's own task"
        self.expert, self.decoy = expert, decoy
        self.offset = np.asarray(offset, dtype=np.float64)
        self.stage = "decoy"  # -> "squeeze" -> "expert"

    def reset(self, env: SimEnv) -> None:
        self.expert.reset(env)
        self._view = _ShiftedView(env, self.decoy.pick_key, self.offset)
        self.decoy.reset(self._view)
        self.stage, self._width, self._squeezed = "decoy", None, 0

    def act(self, env: SimEnv) -> tuple[np.ndarray, np.ndarray]:
        """(the expert's action [7], to record; the action [7] to execute)."""
        executed = None
        if self.stage == "decoy":
            executed = self.decoy.act(self._view)
            if self.decoy.phase not in PICK_PHASES:
                self.stage = "squeeze"
        if self.stage == "squeeze":
            width = finger_width(env.privileged_state())
            settled = self._width is not None and abs(width - self._width) < self.SETTLED
            self._width, self._squeezed = width, self._squeezed + 1
            if settled or self._squeezed > self.MAX_SQUEEZE:
                self.stage = "expert"
                self.expert.reset(env)  # plan from the scene the miss left
            else:
                executed = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, CLOSE])
        label = self.expert.act(env)
        return label, (label if self.stage == "expert" else executed)


EXPERTS: dict[str, type[ScriptedExpert]] = {
    "lift": LiftExpert,
    "stack": StackExpert,
    "pick_place_can": PickPlaceCanExpert,
}


def make_expert(task: str, grasp_yaw: str = "keep") -> ScriptedExpert:
    if task not in EXPERTS:
        raise ValueError(f"no scripted expert for task {task!r}; experts exist for {sorted(EXPERTS)}")
    return EXPERTS[task](grasp_yaw)
