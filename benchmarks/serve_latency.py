"""Per-chunk latency of `acot serve`: a websocket client on loopback asking for one action chunk at a time.

    .venv/bin/python benchmarks/serve_latency.py --preset small --requests 40 --threads 2 --output serve_latency.json
    .venv/bin/python benchmarks/serve_latency.py --policy runs/sim/policy          # a trained policy instead

Without --policy the preset is randomly initialised (latency does not depend on the weights), with the sim
benchmark's observation layout: two 64x64 cameras sent as 128x128 uint8 (resized server-side), 9-D state,
a prompt. Reported: client round trip (encode + send + inference + reply + decode) and the server's own
inference time, p50/p95 over the timed requests after a warm-up.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np


def build_runner(preset: str | None, policy: str | None, action_steps: int, ear_steps: int, compile_mode: str = "none"):
    import torch

    from acot.data.normalize import Normalizer
    from acot.data.spec import ActionSpace, DatasetSpec, FeatureMap
    from acot.eval.policy_runner import InferenceConfig, PolicyRunner
    from acot.model.policy import ACoTPolicy
    from acot.model.presets import get_preset

    spec = DatasetSpec(
        "sim",
        image_size=(64, 64),
        use_state=True,
        action_space=ActionSpace(),
        features=FeatureMap(
            cameras={"agentview_image": "front", "robot0_eye_in_hand_image": "wrist"},
            state_keys=("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"),
            image_fix="none",
        ),
    )
    inference = InferenceConfig(action_steps=action_steps, ear_steps=ear_steps, device="cpu", compile=compile_mode)
    if policy is not None:
        return PolicyRunner.from_dir(policy, spec, inference), spec
    torch.manual_seed(0)
    cfg = get_preset(preset)
    identity = {"mean": np.zeros(spec.action_space.dim), "std": np.ones(spec.action_space.dim)}
    stats = {
        "state": {"mean": np.zeros(9), "std": np.ones(9)},
        "actions": identity,
        "coarse_actions": identity,
    }
    runner = PolicyRunner(
        ACoTPolicy(cfg),
        cfg,
        Normalizer.from_stats(stats),
        spec,
        action_steps=action_steps,
        ear_steps=ear_steps,
    )
    if compile_mode != "none":
        runner.compile(compile_mode)  # as PolicyRunner.from_dir does: warmed up before the server starts
    return runner, spec


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--preset", default="small")
    parser.add_argument("--policy", default=None, help="a policy directory (overrides --preset)")
    parser.add_argument("--requests", type=int, default=40)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the server")
    parser.add_argument("--image-size", type=int, default=128, help="side of the images the client sends")
    parser.add_argument("--action-steps", type=int, default=10)
    parser.add_argument("--ear-steps", type=int, default=10)
    parser.add_argument("--compile", default="none", help="serve.inference.compile: none | default | graphs")
    parser.add_argument("--output", type=Path, default=None)
    args = parser.parse_args()

    import torch
    from websockets.sync.client import connect

    from acot.eval.metrics import percentiles
    from acot.serve.protocol import packb, unpackb
    from acot.serve.server import PolicyServer, ServerConfig

    torch.set_num_threads(args.threads)
    runner, _ = build_runner(args.preset, args.policy, args.action_steps, args.ear_steps, args.compile)
    rng = np.random.default_rng(0)
    size = args.image_size
    round_trip, server_ms = [], []
    server = PolicyServer(runner, ServerConfig(port=0, log_every=10**9)).start()
    with server, connect(f"ws://127.0.0.1:{server.port}", compression=None, max_size=None) as ws:
        unpackb(ws.recv(timeout=30))
        for i in range(args.warmup + args.requests):
            obs = {
                "observation.images.front": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
                "observation.images.wrist": rng.integers(0, 256, (size, size, 3), dtype=np.uint8),
                "observation.state": rng.normal(size=9).astype(np.float32),
                "prompt": "lift the red cube",
            }
            start = time.perf_counter()
            ws.send(packb(obs))
            reply = unpackb(ws.recv(timeout=300))
            elapsed = (time.perf_counter() - start) * 1e3
            if i >= args.warmup:
                round_trip.append(elapsed)
                server_ms.append(reply["server_timing"]["infer_ms"])
    result = {
        "policy": args.policy or f"random {args.preset}",
        "variant": runner.cfg.variant,
        "action_steps": args.action_steps,
        "ear_steps": args.ear_steps,
        "compile": args.compile,
        "chunk": [runner.cfg.action_horizon, runner.spec.action_space.dim],
        "torch_threads": args.threads,
        "cpu": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
        "load_avg_1m": os.getloadavg()[0],
        "round_trip_ms": percentiles(round_trip, (50, 95)),
        "server_infer_ms": percentiles(server_ms, (50, 95)),
    }
    print(json.dumps(result, indent=2))
    if args.output:
        args.output.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
