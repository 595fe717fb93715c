"""The contract between evaluation and a benchmark: a suite of tasks, each a seeded episodic environment.

A benchmark adapter (sim, LIBERO, LIBERO-Plus, VLABench) is a `Suite`; the controllers that act in it
(the trained policy, the scripted expert, a random policy; see rollout.py) never know which. N benchmarks and
M controllers cost N + M adapters.

    suite = SimSuite(SimSuiteConfig(tasks=("lift",)), spec)
    env = suite.make_env("lift")                 # EvalEnv
    obs = env.reset(episode)                     # policy features: LeRobot names, dataset resolution
    obs, reward, done, info = env.step(action)   # done: success or the step budget is spent

Observations leave the adapter exactly as the dataset stores them: the benchmark's FeatureMap picks and
renames cameras and state keys, images get the dataset's orientation fix and are resized to the dataset's
image size with the converter's own function. A policy therefore sees at evaluation what it saw in training.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from acot.data.images import fix_images
from acot.data.spec import IMAGE_PREFIX, STATE, DatasetSpec

Obs = dict[str, np.ndarray]


@dataclass(frozen=True, order=True)
class EpisodeSpec:
    """One evaluation episode: `index` counts the task's trials, `seed` fixes its initial scene."""

    task: str
    index: int
    seed: int

    @property
    def key(self) -> str:
        return f"{self.task}/{self.index}"


class EvalEnv(Protocol):
    @property
    def instruction(self) -> str: ...

    @property
    def max_steps(self) -> int: ...

    def reset(self, episode: EpisodeSpec) -> Obs:
        """Start `episode`: its seed (and, where the benchmark has them, its index into fixed initial
        states) determines the initial scene."""
        ...

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, dict[str, Any]]: ...

    def is_success(self) -> bool: ...

    def close(self) -> None: ...


class Suite(Protocol):
    """A benchmark's task list, per-task budgets and env factory. Must be picklable (Ray ships it)."""

    name: str

    def tasks(self) -> list[str]: ...

    def make_env(self, task: str) -> EvalEnv: ...

    def max_steps(self, task: str) -> int: ...

    def describe(self) -> dict[str, Any]:
        """JSON-ready settings that change results (logged, and part of the resume fingerprint)."""
        ...


def seeded_episodes(tasks: list[str], trials: int, seed: int) -> list[EpisodeSpec]:
    """Task-major episodes with seeds seed, seed+1, ... per task (the same trial index gets the same seed in
    every task, as in openpi's LIBERO evaluation, which seeds once and walks the init states in order)."""
    if trials < 1:
        raise ValueError(f"rollout.episodes (trials per task) must be >= 1, got {trials}")
    return [EpisodeSpec(task, i, seed + i) for task in tasks for i in range(trials)]


def to_features(raw: Mapping[str, np.ndarray], spec: DatasetSpec) -> Obs:
    """Raw env observation (keys named as in the benchmark's raw demos) -> the dataset's LeRobot features."""
    fmap = spec.features
    missing = [k for k in (*fmap.cameras, *fmap.state_keys) if k not in raw]
    if missing:
        raise ValueError(
            f"the env observation has no {missing[0]!r} (it has {sorted(raw)}); the benchmark's "
            "spec.features (cameras / state_keys) must name the env's keys"
        )
    out = {
        IMAGE_PREFIX + cam: fix_images(np.asarray(raw[key])[None], spec)[0]
        for key, cam in fmap.cameras.items()
    }
    if fmap.state_keys:
        out[STATE] = np.concatenate([np.asarray(raw[k], np.float32).reshape(-1) for k in fmap.state_keys])
    return out


def first_camera(obs: Obs, spec: DatasetSpec) -> np.ndarray:
    """The frame videos show: the dataset's first camera, upright. [H, W, 3] uint8."""
    return obs[spec.features.image_features[0]]


class RawEvalEnv:
    """An EvalEnv over a benchmark's raw env, here or in another venv (a `SubprocessEnv` proxy, see
    subprocess_env.py). The raw env speaks the benchmark's own observation keys; this maps them to the
    dataset's features and enforces the step budget, identically for every such benchmark (LIBERO, VLABench).
    """

    def __init__(self, raw: Any, spec: DatasetSpec, max_steps: int, instruction: str = ""):
        self.raw, self.spec, self._max_steps = raw, spec, max_steps
        self._instruction, self._t = instruction, 0

    @property
    def instruction(self) -> str:
        return self._instruction

    @property
    def max_steps(self) -> int:
        return self._max_steps

    def _call(self, method: str, *args: Any) -> Any:
        if hasattr(self.raw, "call"):  # a SubprocessEnv proxy
            return self.raw.call(method, *args)
        return getattr(self.raw, method)(*args)

    def reset(self, episode: EpisodeSpec) -> Obs:
        self._t = 0
        raw = self._call("reset", episode.seed, episode.index)
        self._instruction = self._call("instruction")
        return to_features(raw, self.spec)

    def step(self, action: np.ndarray) -> tuple[Obs, float, bool, dict[str, Any]]:
        raw, reward, done, info = self._call("step", np.asarray(action, np.float64))
        self._t += 1
        obs = to_features(raw, self.spec)
        return obs, reward, bool(done) or self._t >= self._max_steps, info

    def is_success(self) -> bool:
        return bool(self._call("is_success"))

    def close(self) -> None:
        self.raw.close()  # the raw env's close, or SubprocessEnv.close (which ends the child)
