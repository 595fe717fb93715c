"""Chunk latency of several policies, measured side by side in one process.

    .venv/bin/python benchmarks/chunk_latency.py sweeps/sim-kv-ratio/trial_{0,1,2,3}/run/policy \
        --benchmark sim --rounds 300 --threads 1 --output chunk_latency.json

A rollout's latency percentiles (eval.json) are taken while its environment workers step MuJoCo and render,
and each trial's rollout runs at another time: fine for one policy, but machine speed here varies by the hour,
so two trials' latencies mix their policies' difference with the machine's. This script loads every policy once and times
`PolicyRunner.infer` (one chunk: preprocessing, both flows' Euler steps, unnormalising, the safety clamp) in
interleaved rounds, each round in a fresh random order, so drift and background load fall on all of them
alike. Observations are synthetic (random images at the model's size, zero state, one prompt): the cost of a
chunk depends on shapes, not values. Reports p50 / p95 / mean per policy and each p50 as a ratio to the
first policy's. Readings are in docs/experiments/sim-log.md; a benchmark, not a test of speed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402


def observation(runner, rng: np.random.Generator) -> dict:
    side = runner.cfg.image_size
    obs = {key: rng.integers(0, 256, (side, side, 3), dtype=np.uint8) for key in runner.cfg.image_keys}
    if runner.state_dim is not None:
        obs["observation.state"] = np.zeros(runner.state_dim, np.float32)
    obs["prompt"] = "lift the red cube"
    return obs


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", nargs="+", type=Path, help="policy directories written by acot train")
    parser.add_argument("--benchmark", default="sim", help="the benchmark the policies were trained on")
    parser.add_argument("--rounds", type=int, default=300, help="timed chunks per policy")
    parser.add_argument("--warmup", type=int, default=10, help="untimed chunks per policy first")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (a rollout worker uses 1)")
    parser.add_argument("--compile", default="none", help="serve.inference.compile: none | default | graphs")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--output", type=Path, help="write the result as JSON here too")
    args = parser.parse_args(argv)
    missing = [p for p in args.policies if not (p / "model.safetensors").is_file()]
    if missing:
        parser.error(f"{missing[0]} is not a policy directory (no model.safetensors)")
    if args.rounds < 1 or args.warmup < 0 or args.threads < 1:
        parser.error("--rounds and --threads must be >= 1, --warmup >= 0")

    from acot.eval.policy_runner import InferenceConfig, PolicyRunner
    from pipelines.cli import compose
    from pipelines.common import dataset_spec

    torch.set_num_threads(args.threads)
    spec = dataset_spec(compose([f"benchmark={args.benchmark}"]))
    inference = InferenceConfig(device="cpu", compile=args.compile)
    runners = [PolicyRunner.from_dir(p, spec, inference) for p in args.policies]
    rng = np.random.default_rng(args.seed)
    inputs = [observation(r, rng) for r in runners]
    for runner, obs in zip(runners, inputs):
        for i in range(args.warmup):
            runner.infer(obs, seed=i)

    times: list[list[float]] = [[] for _ in runners]  # [policy][round] milliseconds
    for round_ in range(args.rounds):
        for i in rng.permutation(len(runners)):
            start = time.perf_counter()
            runners[i].infer(inputs[i], seed=round_)
            times[i].append((time.perf_counter() - start) * 1e3)
        if (round_ + 1) % 50 == 0:
            print(f"round {round_ + 1}/{args.rounds}", file=sys.stderr, flush=True)

    base = float(np.median(times[0]))
    rows = []
    for path, runner, ms in zip(args.policies, runners, times):
        ms = np.asarray(ms)
        rows.append(
            {
                "policy": str(path),
                "variant": runner.cfg.variant,
                "kv_downsample_ratio": runner.cfg.iar.kv_downsample_ratio if runner.cfg.uses_iar else None,
                "p50_ms": float(np.median(ms)),
                "p95_ms": float(np.percentile(ms, 95)),
                "mean_ms": float(ms.mean()),
                "p50_ratio": float(np.median(ms)) / base,
            }
        )
    result = {"benchmark": args.benchmark, "rounds": args.rounds, "threads": args.threads, "compile": args.compile,
              "policies": rows}
    print(f"{'policy':<60} {'variant':>8} {'r':>3} {'p50 ms':>8} {'p95 ms':>8} {'x p50':>6}")
    for row in rows:
        r = row["kv_downsample_ratio"] or "-"
        print(
            f"{row['policy'][-60:]:<60} {row['variant']:>8} {r:>3} {row['p50_ms']:8.1f} {row['p95_ms']:8.1f} "
            f"{row['p50_ratio']:6.2f}"
        )
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
