"""The real LIBERO env in its own venv: `ACOT_LIBERO_PYTHON=<venv>/bin/python pytest -m libero`.

Install steps: acot/eval/envs/libero.py's docstring. Without ACOT_LIBERO_PYTHON these tests skip. They check
what the fake in fake_libero.py can only assume: the observation keys and state layout, the orientation of
both cameras after the dataset's 180-degree fix, the budgets and the env's horizon, and the whole
`acot rollout benchmark=libero` path (Ray env worker -> LIBERO child process -> policy actor, or -> `acot
serve` with rollout.method=server).
"""

from __future__ import annotations

import dataclasses
import json
import os
import time

import numpy as np
import pytest

from acot.data.spec import DatasetSpec
from acot.eval.controllers import RandomController
from acot.eval.envs.base import EpisodeSpec
from acot.eval.envs.libero import LiberoSuite, LiberoSuiteConfig
from acot.eval.rollout import run_episode

PYTHON = os.environ.get("ACOT_LIBERO_PYTHON")
pytestmark = [
    pytest.mark.libero,
    pytest.mark.skipif(
        not PYTHON, reason="set ACOT_LIBERO_PYTHON to the LIBERO venv's python (acot/eval/envs/libero.py)"
    ),
]
SPEC = DatasetSpec("libero", image_size=(128, 128))
FRONT, WRIST = "observation.images.front", "observation.images.wrist"


def _config(**overrides) -> LiberoSuiteConfig:
    base = {"task_ids": (0,), "camera_size": 128, "python": PYTHON}
    return LiberoSuiteConfig(**{**base, **overrides, "config_path": os.environ.get("ACOT_LIBERO_CONFIG")})


def test_observations_budget_and_orientation_of_the_real_env():
    assert _config().max_steps == 220 and _config(budget="official").max_steps == 660  # libero_spatial
    env = LiberoSuite(_config(budget=20), SPEC).make_env("t00")
    try:
        assert env.instruction.startswith("pick up the black bowl between the plate and the ramekin")
        assert env.raw.describe == {"instruction": env.instruction, "init_states": 50, "horizon": 30}
        obs = env.reset(EpisodeSpec("t00", 0, 7))
        assert sorted(obs) == [FRONT, WRIST, "observation.state"]
        assert obs[FRONT].shape == (128, 128, 3) and obs[FRONT].dtype == np.uint8
        # state = ee_pos (3) + axis-angle (3) + gripper fingers (2); the arm starts above the table with the
        # gripper open (fingers at about +-0.04 m) and the hand pointing down (a rotation of ~pi).
        state = obs["observation.state"]
        assert state.shape == (8,) and 0.8 < state[2] < 1.4
        assert 2.5 < np.linalg.norm(state[3:6]) < 3.3 and state[6] > 0.02 and state[7] < -0.02
        # Upright after the fix, as in openpi's conversion of LIBERO's demos: the front camera sees the grey
        # wall at the top and the wooden table (red >> blue) at the bottom; the wrist camera has its dark
        # gripper fingers at the bottom.
        red_minus_blue = obs[FRONT][..., 0].astype(int) - obs[FRONT][..., 2]
        assert red_minus_blue[-20:].mean() > red_minus_blue[:20].mean() + 15
        assert obs[WRIST][-20:].mean() < obs[WRIST][:20].mean() - 40
        start = time.perf_counter()
        result, frames = run_episode(
            env, RandomController(SPEC.action_space, 10), EpisodeSpec("t00", 0, 7), 5, FRONT
        )
        print(
            f"LIBERO env steps/s (2 cameras at 128, stock render, incl. reset): {20 / (time.perf_counter() - start):.2f}"
        )
        assert result.length == 20 and result.max_steps == 20 and len(frames) == 21
    finally:
        env.close()


def test_acot_rollout_on_libero_spatial(tmp_path):
    import torch

    from acot.model.policy import ACoTPolicy
    from acot.model.presets import tiny
    from acot.model.weights import save_policy
    from pipelines.cli import main

    torch.manual_seed(0)
    cfg = dataclasses.replace(tiny(), action_dim=7, action_horizon=10, ref_horizon=15)  # LIBERO: no state
    unit = lambda d: {"mean": [0.0] * d, "std": [1.0] * d}  # noqa: E731
    policy = save_policy(
        tmp_path / "policy", ACoTPolicy(cfg), cfg, {"actions": unit(7), "coarse_actions": unit(7)}
    )
    out = tmp_path / "rollout.json"
    args = [
        "rollout",
        "benchmark=libero",
        f"policy={policy}",
        f"output={out}",
        f"rollout.dir={tmp_path / 'run'}",
        "rollout.episodes=1",
        "rollout.workers=1",
        "rollout.progress=false",
        "rollout.env.task_ids=[0]",
        "rollout.env.budget=12",
        "rollout.env.camera_size=128",
        f"rollout.env.python={PYTHON}",
        "serve.inference.action_steps=2",
        "serve.inference.ear_steps=2",
        f"mlflow.tracking_uri=sqlite:///{tmp_path / 'mlflow.db'}",
    ]
    assert main(args) == 0
    metrics = json.loads(out.read_text())
    assert metrics["episodes"] == 1 and metrics["max_steps"] == {"t00": 12}
    assert metrics["mean_episode_length"] == 12 and metrics["policy_latency_ms"]["n"] == 3  # ceil(12 / 5)
    assert (tmp_path / "run" / "videos" / "t00" / "0000.mp4").stat().st_size > 0

    # The deployment route: the same policy behind `acot serve` (openpi protocol), the LIBERO env in its venv.
    from pipelines.cli import compose
    from pipelines.serve import build_server

    flow = ["serve.inference.action_steps=2", "serve.inference.ear_steps=2"]
    server = build_server(compose(["benchmark=libero", f"policy={policy}", "serve.port=0", *flow]))
    with server.start():
        served = [a for a in args if not a.startswith(("policy=", "output=", "rollout.dir="))]
        served += ["rollout.method=server", f"rollout.server=ws://127.0.0.1:{server.port}"]
        served += [f"output={tmp_path / 'served.json'}", f"rollout.dir={tmp_path / 'served'}"]
        assert main(served) == 0
        assert server.latency.requests == 3
    remote = json.loads((tmp_path / "served.json").read_text())
    assert remote["per_task"] == metrics["per_task"] and remote["mean_episode_length"] == 12
