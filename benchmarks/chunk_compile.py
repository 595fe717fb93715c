"""Action-chunk latency, eager against the compiled denoising step, per variant and batch size, side by side.

    .venv/bin/python benchmarks/chunk_compile.py --preset small --device cpu --batches 1 8 \
        --modes none default --rounds 30 --output chunk_compile_small_cpu.json
    python benchmarks/chunk_compile.py --preset full --device cuda --variants baseline ear_iar \
        --modes none default graphs --batches 1 --output chunk_compile_full_cuda.json

A chunk is `ACoTPolicy.sample_actions` (one prefix pass, 10 EAR + 10 action Euler steps) on random inputs of
the preset's shapes (latency depends on shapes, not values). Every (variant, mode) policy is built and, when
compiled, warmed up at each batch size first (the compile time is reported); then the chunks are timed in
interleaved rounds, each round in a fresh random order, so machine drift falls on all alike. Reports p50 / p95
per (variant, mode, batch), the compiled / eager ratio, each variant's p50 over the baseline's, and the max
difference between a compiled chunk and the eager one on the same noise. On CUDA: bf16 autocast, frozen weights
in bf16, as model_speed.py. A benchmark, not a test of speed.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import platform
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from acot.model.config import VARIANTS  # noqa: E402
from acot.model.observation import Observation  # noqa: E402
from acot.model.sampler import COMPILE_MODES  # noqa: E402


def observation(cfg, batch: int, device: torch.device, seed: int = 0) -> Observation:
    g = torch.Generator().manual_seed(seed)
    images = {k: (torch.rand(batch, 3, cfg.image_size, cfg.image_size, generator=g) * 2 - 1).to(device)
              for k in cfg.image_keys}  # fmt: skip
    masks = {k: torch.ones(batch, dtype=torch.bool, device=device) for k in cfg.image_keys}
    tokens = torch.randint(3, 200, (batch, cfg.max_token_len), generator=g).to(device)
    token_mask = torch.arange(cfg.max_token_len, device=device)[None].expand(batch, -1) < cfg.max_token_len * 3 // 4
    state = (torch.rand(batch, cfg.state_dim, generator=g) * 2 - 1).to(device)
    return Observation(images, masks, tokens, token_mask, state)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="small")
    p.add_argument("--device", default="cpu")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    p.add_argument("--modes", nargs="+", default=["none", "default"], choices=COMPILE_MODES)
    p.add_argument("--batches", nargs="+", type=int, default=[1, 8])
    p.add_argument("--rounds", type=int, default=30, help="timed chunks per (variant, mode, batch)")
    p.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    p.add_argument("--output", type=Path, required=True)
    args = p.parse_args(argv)
    if "baseline" not in args.variants:
        args.variants = ["baseline", *args.variants]
    if "none" not in args.modes:
        args.modes = ["none", *args.modes]
    if args.threads:
        torch.set_num_threads(args.threads)

    from acot.model.freeze import cast_frozen
    from acot.model.policy import ACoTPolicy
    from acot.model.presets import get_preset
    from acot.model.sampler import graph_count

    device = torch.device(args.device)
    on_gpu = device.type == "cuda"
    autocast = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if on_gpu else contextlib.nullcontext

    def sync() -> None:
        if on_gpu:
            torch.cuda.synchronize(device)

    base = get_preset(args.preset)
    runs, compile_s, max_diff = {}, {}, {}
    for variant in args.variants:
        cfg = dataclasses.replace(base, variant=variant)
        eager_out = {}
        torch.manual_seed(0)
        with torch.device(device):  # initialised where it runs (a full-size host init takes minutes)
            policy = ACoTPolicy(cfg).eval()
        if on_gpu:
            cast_frozen(policy, torch.bfloat16)
        # one policy per variant, its modes as compiled step functions beside each other (a full-size policy
        # per mode would not fit one card three times over)
        steps = {}
        for mode in args.modes:
            policy.compile_sampler(mode)
            steps[mode] = policy.velocity_step
            for batch in args.batches:
                obs = observation(cfg, batch, device)
                g = torch.Generator().manual_seed(1)
                noise = torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=g).to(device)
                coarse = torch.randn(batch, cfg.ref_horizon, cfg.action_dim, generator=g).to(device)

                def chunk(policy=policy, step=steps[mode], obs=obs, noise=noise, coarse=coarse):
                    policy.velocity_step = step
                    with torch.no_grad(), autocast():
                        return policy.sample_actions(obs, noise=noise, coarse_noise=coarse)["actions"]

                start = time.perf_counter()
                out = chunk()
                sync()
                key = (variant, mode, batch)
                compile_s[key] = time.perf_counter() - start
                if mode == "none":
                    eager_out[batch] = out.float()
                else:
                    max_diff[key] = float((out.float() - eager_out[batch]).abs().max())
                runs[key] = (chunk, [])
            print(f"{variant} {mode}: ready ({graph_count()} graphs compiled so far)", flush=True)
    graphs_before = graph_count()
    keys = list(runs)
    for _ in range(args.rounds):
        random.shuffle(keys)
        for key in keys:
            fn, times = runs[key]
            sync()
            start = time.perf_counter()
            fn()
            sync()
            times.append((time.perf_counter() - start) * 1e3)
    rows = []
    for (variant, mode, batch), (_, times) in runs.items():
        p50, p95 = np.percentile(times, [50, 95])
        rows.append({"variant": variant, "mode": mode, "batch": batch, "p50_ms": float(p50), "p95_ms": float(p95),
                     "first_call_s": compile_s[variant, mode, batch],
                     "max_abs_diff_vs_eager": max_diff.get((variant, mode, batch))})  # fmt: skip
    p50 = {(r["variant"], r["mode"], r["batch"]): r["p50_ms"] for r in rows}
    for r in rows:
        r["vs_eager"] = r["p50_ms"] / p50[r["variant"], "none", r["batch"]]
        r["vs_baseline"] = r["p50_ms"] / p50["baseline", r["mode"], r["batch"]]
    report = {
        "preset": args.preset,
        "device": torch.cuda.get_device_name(device) if on_gpu else platform.processor() or platform.machine(),
        "dtype": "bf16 autocast" if on_gpu else "float32",
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "rounds": args.rounds,
        "recompiled_while_timing": graph_count() - graphs_before,
        "rows": rows,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2))
    print(f"{'variant':9s} {'mode':8s} {'batch':>5s} {'p50 ms':>9s} {'p95 ms':>9s} {'x eager':>8s} {'x base':>7s}")
    for r in rows:
        print(f"{r['variant']:9s} {r['mode']:8s} {r['batch']:5d} {r['p50_ms']:9.1f} {r['p95_ms']:9.1f} "
              f"{r['vs_eager']:8.2f} {r['vs_baseline']:7.2f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
