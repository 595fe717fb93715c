"""First-frame inputs (FeatureMap.first_frame_cameras) at evaluation: the envs add the episode's first image
to every observation, and a policy that needs them is refused by a benchmark config that lacks them."""

from __future__ import annotations

import numpy as np
import pytest

from acot.configs import from_dict
from acot.data.spec import DatasetSpec
from acot.eval.envs.base import EpisodeSpec, RawEvalEnv
from acot.eval.policy_runner import check_first_frames

SPEC = {
    "name": "moving",
    "image_size": [8, 8],
    "use_state": True,
    "features": {
        "cameras": {"agentview": "front", "hand": "wrist"},
        "state_keys": ["proprio"],
        "image_fix": "none",
        "first_frame_cameras": ["front"],
    },
}
FRONT, WRIST, FIRST = "observation.images.front", "observation.images.wrist", "observation.images.front_first"


class MovingRaw:
    """A raw env whose images change every step (brightness = 10 * t + 20 * seed)."""

    def reset(self, seed: int, index: int) -> dict:
        self.seed, self.t = seed, 0
        return self._obs()

    def step(self, action):
        self.t += 1
        return self._obs(), 0.0, False, {}

    def instruction(self) -> str:
        return "move"

    def is_success(self) -> bool:
        return False

    def close(self) -> None:
        pass

    def _obs(self) -> dict:
        value = np.uint8(10 * self.t + 20 * self.seed)
        return {"agentview": np.full((8, 8, 3), value), "hand": np.full((8, 8, 3), value), "proprio": [0.0]}


def test_every_observation_carries_the_episodes_first_front_image():
    env = RawEvalEnv(MovingRaw(), from_dict(DatasetSpec, SPEC), max_steps=5)
    for seed in (1, 2):  # a new episode takes its own first frame
        obs = env.reset(EpisodeSpec("t", 0, seed))
        first = obs[FRONT].copy()
        np.testing.assert_array_equal(obs[FIRST], first)
        for t in range(1, 4):
            obs, *_ = env.step(np.zeros(7))
            assert obs[FRONT][0, 0, 0] == 10 * t + 20 * seed  # the current frame moves on
            np.testing.assert_array_equal(obs[FIRST], first)
            assert WRIST + "_first" not in obs


def test_without_first_frame_cameras_the_observation_is_unchanged():
    spec = from_dict(DatasetSpec, {**SPEC, "features": {**SPEC["features"], "first_frame_cameras": []}})
    obs = RawEvalEnv(MovingRaw(), spec, max_steps=5).reset(EpisodeSpec("t", 0, 1))
    assert set(obs) == {FRONT, WRIST, "observation.state"}


def test_a_policy_taking_first_frames_needs_a_benchmark_that_derives_them():
    with_first = from_dict(DatasetSpec, SPEC)
    without = from_dict(DatasetSpec, {**SPEC, "features": {**SPEC["features"], "first_frame_cameras": []}})
    check_first_frames((FRONT, WRIST, FIRST), with_first)
    check_first_frames((FRONT, WRIST), without)
    with pytest.raises(ValueError, match=r"first_frame_cameras=\[front\]"):
        check_first_frames((FRONT, WRIST, FIRST), without)
