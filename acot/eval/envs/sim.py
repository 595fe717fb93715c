"""The embedded `sim` suite (robosuite Lift / Stack / PickPlaceCan via acot.sim), evaluated as it was collected.

The env is acot.sim's `SimEnv` with the render profile collection used (its fields come from the same
config section), so evaluation images are drawn exactly like the training images. Held-out seeds: the
default `rollout.seed` starts far above any collection seed (collection uses `collect.seed + i`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from acot.data.spec import DatasetSpec
from acot.eval.envs.base import EpisodeSpec, Obs, to_features
from acot.sim.render import RenderProfile
from acot.sim.tasks import get_task


@dataclass(frozen=True)
class SimSuiteConfig:
    tasks: tuple[str, ...] = ("lift", "stack", "pick_place_can")
    render: dict[str, Any] = field(
        default_factory=dict
    )  # RenderProfile fields; camera size defaults to the dataset's
    max_steps: dict[str, int] = field(default_factory=dict)  # per-task budget overrides (default: the task's)

    def __post_init__(self):
        if not self.tasks:
            raise ValueError("rollout.env.tasks is empty; name at least one sim task")
        object.__setattr__(self, "tasks", tuple(self.tasks))
        for name in (*self.tasks, *self.max_steps):
            get_task(name)  # raises with a "did you mean" for a typo
        bad = {k: v for k, v in self.max_steps.items() if not (isinstance(v, int) and v > 0)}
        if bad:
            raise ValueError(f"rollout.env.max_steps must be positive integers, got {bad}")


class SimEvalEnv:
    """A SimEnv speaking the dataset's feature names."""

    def __init__(self, task: str, spec: DatasetSpec, render: RenderProfile, max_steps: int | None):
        from acot.sim.env import SimEnv

        self.spec = spec
        # model_seed fixes what robosuite draws at construction (Lift's cube size): every worker, and
        # collection, then builds the same scene.
        self.sim_env = SimEnv(task, render)  # the scripted expert reads privileged state through it
        self._max_steps = max_steps or self.sim_env.max_steps
        self._t = 0

    @property
    def instruction(self) -> str:
        return self.sim_env.instruction

    @property
    def max_steps(self) -> int:
        return self._max_steps

    def reset(self, episode: EpisodeSpec) -> Obs:
        self._t = 0
        return to_features(self.sim_env.reset(episode.seed), self.spec)

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, dict[str, Any]]:
        raw, reward, _, info = self.sim_env.step(action)
        self._t += 1
        done = bool(info["success"]) or self._t >= self._max_steps
        return to_features(raw, self.spec), reward, done, info

    def is_success(self) -> bool:
        return self.sim_env.is_success()

    def close(self) -> None:
        self.sim_env.close()


class SimSuite:
    name = "sim"

    def __init__(self, config: SimSuiteConfig, spec: DatasetSpec):
        self.config = config
        self.spec = spec
        h, w = spec.image_size
        self.render = RenderProfile(**{"image_height": h, "image_width": w, **config.render})

    def tasks(self) -> list[str]:
        return list(self.config.tasks)

    def max_steps(self, task: str) -> int:
        return self.config.max_steps.get(task, get_task(task).max_steps)

    def make_env(self, task: str) -> SimEvalEnv:
        return SimEvalEnv(task, self.spec, self.render, self.max_steps(task))

    def describe(self) -> dict[str, Any]:
        render = self.render.to_dict()
        render.pop("mesh_cache_dir", None)  # where meshes are cached does not change results
        return {
            "suite": self.name,
            "tasks": self.tasks(),
            "max_steps": {t: self.max_steps(t) for t in self.tasks()},
            "render": render,
        }
