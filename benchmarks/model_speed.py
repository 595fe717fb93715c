"""Train-step time and action-chunk latency of every ACoT variant against `baseline`, written as JSON.

    python benchmarks/model_speed.py --preset small --device cpu --output model_speed_small_cpu.json
    python benchmarks/model_speed.py --preset full --device cuda --batch-size 8 --output model_speed_full_h100.json

A train step is forward + backward + AdamW update on random inputs (one prefix pass per step, as in
training); a chunk is `sample_actions` for one observation with 10 EAR + 10 action Euler steps. On CUDA
everything runs under bf16 autocast with frozen weights stored in bf16, and the achieved TFLOP/s of the
train step is reported (FLOPs counted by torch.utils.flop_counter on one step). This is a benchmark, not a
test: the numbers depend on the machine.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from acot.model.config import VARIANTS, ModelConfig
from acot.model.freeze import cast_frozen, count_parameters
from acot.model.observation import Observation
from acot.model.policy import ACoTPolicy
from acot.model.presets import get_preset


def _observation(cfg: ModelConfig, batch: int, device: torch.device) -> Observation:
    images = {
        k: torch.rand(batch, 3, cfg.image_size, cfg.image_size, device=device) * 2 - 1 for k in cfg.image_keys
    }
    masks = {k: torch.ones(batch, dtype=torch.bool, device=device) for k in cfg.image_keys}
    tokens = torch.randint(3, 200, (batch, cfg.max_token_len), device=device)
    token_mask = (
        torch.arange(cfg.max_token_len, device=device)[None].expand(batch, -1) < cfg.max_token_len * 3 // 4
    )
    state = torch.rand(batch, cfg.state_dim, device=device) * 2 - 1
    return Observation(images, masks, tokens, token_mask, state)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


@dataclasses.dataclass
class Bench:
    """One variant ready to time: closures over its policy, optimiser and inputs."""

    policy: ACoTPolicy
    train_step: Callable[[], None]
    chunk: Callable[[], None]
    step_times: list[float] = dataclasses.field(default_factory=list)
    chunk_times: list[float] = dataclasses.field(default_factory=list)


def make_bench(cfg: ModelConfig, args: argparse.Namespace, device: torch.device) -> Bench:
    torch.manual_seed(0)
    with torch.device(device):  # initialised where it runs: a full-size init on the host takes minutes
        policy = ACoTPolicy(cfg)
    on_gpu = device.type == "cuda"
    if on_gpu:
        cast_frozen(policy, torch.bfloat16)
    params = [p for p in policy.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=1e-5, betas=(0.9, 0.95), weight_decay=1e-10, fused=on_gpu)
    obs = _observation(cfg, args.batch_size, device)
    one = _observation(cfg, 1, device)
    actions = torch.randn(args.batch_size, cfg.action_horizon, cfg.action_dim, device=device)
    coarse = torch.randn(args.batch_size, cfg.ref_horizon, cfg.action_dim, device=device)

    def autocast():
        return torch.autocast("cuda", dtype=torch.bfloat16) if on_gpu else contextlib.nullcontext()

    def train_step() -> None:
        policy.train()
        with autocast():
            loss = policy.compute_loss(obs, actions, coarse, noise_draws=args.noise_draws)["loss"]
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        optimizer.step()

    def chunk() -> None:
        policy.eval()
        with autocast():
            policy.sample_actions(one, action_steps=10, ear_steps=10)

    return Bench(policy, train_step, chunk)


def _time_once(fn: Callable[[], None], device: torch.device) -> float:
    _sync(device)
    start = time.perf_counter()
    fn()
    _sync(device)
    return time.perf_counter() - start


def run_benches(benches: dict[str, Bench], args: argparse.Namespace, device: torch.device) -> None:
    """Round-robin over variants (one step of each per round), so that load changes on a shared machine
    hit every variant alike."""
    for bench in benches.values():
        for _ in range(args.warmup):
            bench.train_step()
            bench.chunk()
    for _ in range(max(args.steps, args.chunks)):
        for bench in benches.values():
            if len(bench.step_times) < args.steps:
                bench.step_times.append(_time_once(bench.train_step, device))
            if len(bench.chunk_times) < args.chunks:
                bench.chunk_times.append(_time_once(bench.chunk, device))


def summarize(bench: Bench, device: torch.device) -> dict:
    with FlopCounterMode(display=False) as counter:
        bench.train_step()
    flops = counter.get_total_flops()
    with FlopCounterMode(display=False) as counter:
        bench.chunk()
    chunk_flops = counter.get_total_flops()
    # best of N (as timeit does): on a shared machine the minimum is the least contended estimate
    step = min(bench.step_times)
    result = {
        "params": count_parameters(bench.policy),
        "trainable_params": count_parameters(bench.policy, trainable_only=True),
        "train_step_s": step,
        "train_step_s_all": bench.step_times,
        "chunk_latency_s": min(bench.chunk_times),
        "train_step_s_median": statistics.median(bench.step_times),
        "chunk_latency_s_median": statistics.median(bench.chunk_times),
        "chunk_latency_s_all": bench.chunk_times,
        "train_step_flops": flops,
        "train_tflops_per_s": flops / step / 1e12,
        "chunk_flops": chunk_flops,
    }
    if device.type == "cuda":
        result["peak_memory_gib"] = torch.cuda.max_memory_allocated(device) / 2**30
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--noise-draws", type=int, default=1)
    parser.add_argument("--steps", type=int, default=5, help="timed train steps per variant")
    parser.add_argument("--chunks", type=int, default=10, help="timed chunk samples per variant")
    parser.add_argument("--warmup", type=int, default=2)
    parser.add_argument("--threads", type=int, default=None, help="torch intra-op threads (CPU)")
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args()
    if "baseline" not in args.variants:
        args.variants = ["baseline", *args.variants]
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = True

    base_cfg = get_preset(args.preset)
    results = {}
    # CPU: all variants live at once and are timed round-robin. GPU (full): one at a time for memory.
    groups = [args.variants] if device.type == "cpu" else [[v] for v in args.variants]
    for group in groups:
        benches = {v: make_bench(dataclasses.replace(base_cfg, variant=v), args, device) for v in group}
        run_benches(benches, args, device)
        for variant, bench in benches.items():
            results[variant] = r = summarize(bench, device)
            print(
                f"{variant:9s} train step {r['train_step_s'] * 1e3:8.1f} ms  chunk {r['chunk_latency_s'] * 1e3:7.1f} ms"
                f"  {r['train_tflops_per_s']:.3f} TFLOP/s  ({r['trainable_params'] / 1e6:.1f}M trainable)",
                flush=True,
            )
        del benches
        if device.type == "cuda":
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(device)
    base = results["baseline"]
    for r in results.values():
        r["train_step_vs_baseline"] = r["train_step_s"] / base["train_step_s"]
        r["chunk_latency_vs_baseline"] = r["chunk_latency_s"] / base["chunk_latency_s"]
        # the structural costs, free of timing noise and dispatch overhead
        r["train_flops_vs_baseline"] = r["train_step_flops"] / base["train_step_flops"]
        r["chunk_flops_vs_baseline"] = r["chunk_flops"] / base["chunk_flops"]
    report = {
        "preset": args.preset,
        "device": torch.cuda.get_device_name(device)
        if device.type == "cuda"
        else platform.processor() or "cpu",
        "dtype": "bf16 autocast" if device.type == "cuda" else "float32",
        "threads": torch.get_num_threads(),
        "batch_size": args.batch_size,
        "noise_draws": args.noise_draws,
        "torch": torch.__version__,
        "targets": {"train_step_vs_baseline": 1.3, "chunk_latency_vs_baseline": 1.6},
        "variants": results,
    }
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2))
    for variant, r in results.items():
        print(
            f"{variant:9s} x{r['train_step_vs_baseline']:.2f} train step (x{r['train_flops_vs_baseline']:.2f} FLOPs), "
            f"x{r['chunk_latency_vs_baseline']:.2f} chunk (x{r['chunk_flops_vs_baseline']:.2f} FLOPs)"
        )


if __name__ == "__main__":
    main()
