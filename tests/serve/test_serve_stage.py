"""`acot serve`'s wiring: a saved policy, the libero alias map and safety clamps from configs/serve/."""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from websockets.sync.client import connect

from acot.model.policy import ACoTPolicy
from acot.model.presets import tiny
from acot.model.weights import save_policy
from acot.serve.protocol import packb, unpackb
from pipelines.cli import compose
from pipelines.common import weights_digest
from pipelines.serve import build_server


def test_build_server_from_config(tmp_path):
    torch.manual_seed(0)
    cfg = dataclasses.replace(tiny(), action_dim=7, action_horizon=10, ref_horizon=15)  # LIBERO: no state
    unit = lambda d: {"mean": [0.0] * d, "std": [5.0] * d}  # noqa: E731
    policy = save_policy(
        tmp_path / "policy", ACoTPolicy(cfg), cfg, {"actions": unit(7), "coarse_actions": unit(7)}
    )
    server = build_server(
        compose(["benchmark=libero", f"policy={policy}", "serve.port=0", "serve.inference.action_steps=1"])
    )
    assert (
        server.config.host == "127.0.0.1"
        and server.config.aliases["observation/image"] == "observation.images.front"
    )
    with server.start(), connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as ws:
        metadata = unpackb(ws.recv(timeout=10))
        assert metadata["benchmark"] == "libero" and metadata["policy_sha256"] == weights_digest(policy)
        rng = np.random.default_rng(0)
        ws.send(
            packb(
                {
                    "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
                    "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
                    "prompt": "put the bowl on the plate",
                }
            )
        )
        reply = unpackb(ws.recv(timeout=60))
    assert reply["actions"].shape == (10, 7) and np.all(np.abs(reply["actions"]) <= 1)
    assert reply["safety"]["fired"]  # std 5 statistics push an untrained policy past the [-1, 1] bounds
