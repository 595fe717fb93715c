"""The embedded `sim` benchmark: robosuite Panda tasks, one language instruction each.

Lift alone saturates quickly (a small CNN flow policy solves it after minutes of CPU
training), so the default suite adds two longer-horizon tasks that need placement
precision: stacking a cube on another and carrying a can into its bin compartment.
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

MAX_OBJECTS = 2  # slots of SimEnv's `object_offsets` (Stack moves one cube onto another)


@dataclass(frozen=True)
class TaskSpec:
    """One benchmark task.

    Attributes:
        name: benchmark name (lower case), used for files and configs.
        env_name: robosuite environment class.
        instruction: the language instruction that conditions the policy.
        max_steps: control steps (20 Hz) before an episode is cut off as a failure.
        env_kwargs: extra robosuite constructor arguments.
        object_keys: robosuite position observables of the objects the task moves, in the order it
            handles them; SimEnv reports them relative to the gripper as `object_offsets`.
    """

    name: str
    env_name: str
    instruction: str
    max_steps: int
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    object_keys: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not self.name or self.name != self.name.lower():
            raise ValueError(f"TaskSpec.name={self.name!r}: use a non-empty lower-case name")
        if not self.instruction.strip():
            raise ValueError(f"TaskSpec {self.name!r}: instruction is empty")
        if self.max_steps <= 0:
            raise ValueError(f"TaskSpec {self.name!r}: max_steps={self.max_steps} must be positive")
        object.__setattr__(self, "object_keys", tuple(self.object_keys))
        if len(self.object_keys) > MAX_OBJECTS:
            raise ValueError(
                f"TaskSpec {self.name!r}: object_keys {self.object_keys} exceed the {MAX_OBJECTS} slots of "
                "object_offsets; raise acot.sim.tasks.MAX_OBJECTS"
            )
        object.__setattr__(self, "env_kwargs", MappingProxyType(dict(self.env_kwargs)))


TASKS: Mapping[str, TaskSpec] = MappingProxyType(
    {
        spec.name: spec
        for spec in (
            TaskSpec("lift", "Lift", "lift the red cube", max_steps=150, object_keys=("cube_pos",)),
            TaskSpec(
                "stack",
                "Stack",
                "stack the red cube on top of the green cube",
                max_steps=300,
                object_keys=("cubeA_pos", "cubeB_pos"),
            ),
            TaskSpec(
                "pick_place_can",
                "PickPlace",
                "pick up the soda can and put it in its bin",
                max_steps=400,
                # One object (the can) in the scene; its target is a fixed bin compartment.
                env_kwargs={"single_object_mode": 2, "object_type": "can"},
                object_keys=("Can_pos",),
            ),
        )
    }
)


def get_task(name: str) -> TaskSpec:
    """Looks a task up by name, suggesting the closest name on a typo."""
    try:
        return TASKS[name]
    except KeyError:
        close = difflib.get_close_matches(name, TASKS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown sim task {name!r}{hint}; known tasks: {sorted(TASKS)}") from None
