"""A tiny randomly initialised policy behind the real PolicyRunner, and a loopback server over it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from acot.data.normalize import Normalizer
from acot.data.spec import ActionSpace, DatasetSpec
from acot.eval.policy_runner import PolicyRunner
from acot.model.config import ConditioningConfig
from acot.model.policy import ACoTPolicy
from acot.model.presets import tiny
from acot.serve.safety import SafetyConfig
from acot.serve.server import PolicyServer, ServerConfig

ACTION_DIM, STATE_DIM = 4, 5
FRONT, WRIST, STATE = "observation.images.front", "observation.images.wrist", "observation.state"
# openpi's LIBERO client keys -> ours (what configs/serve/libero.yaml declares)
OPENPI_ALIASES = {"observation/image": FRONT, "observation/wrist_image": WRIST, "observation/state": STATE}


def make_runner(
    safety: SafetyConfig | None = None, conditioning: ConditioningConfig | None = None
) -> PolicyRunner:
    """`conditioning`: a policy with an environment-state head, whose statistics are mean 1, 2, 3... and
    std 10."""
    torch.manual_seed(0)
    cfg = dataclasses.replace(tiny(), state_mode="discrete", max_token_len=64)
    if conditioning is not None:
        cfg = dataclasses.replace(cfg, conditioning=conditioning)
    space = ActionSpace(dim=ACTION_DIM, low=(-1,) * ACTION_DIM, high=(1,) * ACTION_DIM, gripper_index=3)
    spec = DatasetSpec("test", action_space=space, use_state=True)
    # Wide action statistics: an untrained flow model's samples land far outside [-1, 1], so clamps fire.
    stats = {
        "state": {"mean": np.zeros(STATE_DIM), "std": np.ones(STATE_DIM)},
        "actions": {"mean": np.zeros(ACTION_DIM), "std": np.full(ACTION_DIM, 3.0)},
        "coarse_actions": {"mean": np.zeros(ACTION_DIM), "std": np.full(ACTION_DIM, 3.0)},
    }
    if conditioning is not None:
        dim = conditioning.env_state_dim
        stats["env_state"] = {"mean": np.arange(1.0, dim + 1), "std": np.full(dim, 10.0)}
    return PolicyRunner(
        ACoTPolicy(cfg), cfg, Normalizer.from_stats(stats), spec, safety=safety, action_steps=2, ear_steps=2
    )


def observation(rng: np.random.Generator, size: int = 48, openpi_keys: bool = False) -> dict:
    obs = {
        FRONT: rng.integers(0, 256, (size, size + 8, 3), dtype=np.uint8),
        WRIST: rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
        STATE: rng.normal(size=STATE_DIM).astype(np.float32),
        "prompt": "lift the red cube",
    }
    if openpi_keys:
        inverse = {v: k for k, v in OPENPI_ALIASES.items()}
        obs = {inverse.get(k, k): v for k, v in obs.items()}
    return obs


@pytest.fixture(scope="session")
def runner() -> PolicyRunner:
    return make_runner(SafetyConfig(low=(-1.0,) * ACTION_DIM, high=(1.0,) * ACTION_DIM))


@pytest.fixture()
def server(runner):
    config = ServerConfig(port=0, aliases=OPENPI_ALIASES, max_message_bytes=2**20, log_every=10_000)
    with PolicyServer(runner, config).start() as srv:
        yield srv
