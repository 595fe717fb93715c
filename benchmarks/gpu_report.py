"""Merge the GPU check's parts into one JSON: the card, driver, torch version and every figure, with the
targets it reports against (benchmarks/gpu_check.sh calls it; docs/performance.md says how to run the check)."""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
from pathlib import Path

import torch

# dense bf16 peak of the card (TFLOP/s, no sparsity): the MFU denominator
PEAK_BF16_TFLOPS = {"H100": 989.0, "H200": 989.0, "A100": 312.0, "L40S": 362.0, "RTX 4090": 165.0}
TARGETS = {  # to report against, not to assume (issue: fast inference)
    "ear_iar_chunk_ms_max": 50.0,
    "train_mfu_min": 0.40,
    "ear_iar_over_baseline_chunk_max": 1.4,
    "acot_over_pi05_chunk_max": 1.2,
}


def card(device: str) -> dict:
    if not device.startswith("cuda"):
        return {"name": platform.processor() or platform.machine(), "driver": None, "peak_bf16_tflops": None}
    name = torch.cuda.get_device_name(0)
    try:
        driver = subprocess.run(["nvidia-smi", "--query-gpu=driver_version", "--format=csv,noheader"],
                                capture_output=True, text=True, timeout=30).stdout.strip() or None  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        driver = None
    peak = next((v for k, v in PEAK_BF16_TFLOPS.items() if k in name), None)
    return {"name": name, "driver": driver, "peak_bf16_tflops": peak}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", required=True)
    p.add_argument("--preset", required=True)
    p.add_argument("--model-speed", type=Path, required=True)
    p.add_argument("--chunk-compile", type=Path, required=True)
    p.add_argument("--pi05", type=Path, required=True)
    p.add_argument("--peak-tflops", type=float, help="the card's dense bf16 peak, if not in the table")
    p.add_argument("--output", type=Path, required=True)
    args = p.parse_args(argv)
    speed = json.loads(args.model_speed.read_text())
    chunks = json.loads(args.chunk_compile.read_text())
    pi05 = json.loads(args.pi05.read_text())
    info = card(args.device)
    peak = args.peak_tflops or info["peak_bf16_tflops"]
    train = {}
    for variant, r in speed["variants"].items():
        train[variant] = {"batch": speed["batch_size"], "step_ms": r["train_step_s"] * 1e3,
                          "tflops_per_s": r["train_tflops_per_s"], "mfu": r["train_tflops_per_s"] / peak if peak else None,
                          "peak_memory_gib": r.get("peak_memory_gib"), "params": r["params"],
                          "trainable_params": r["trainable_params"]}  # fmt: skip
    latency = {f"{r['variant']}/{r['mode']}": {"p50_ms": r["p50_ms"], "p95_ms": r["p95_ms"],
                                                "first_call_s": r["first_call_s"]}
               for r in chunks["rows"] if r["batch"] == 1}  # fmt: skip
    best = {v: min(x["p50_ms"] for k, x in latency.items() if k.startswith(v + "/")) for v in ("baseline", "ear_iar")}
    measured = {
        "ear_iar_chunk_ms": best["ear_iar"],
        "train_mfu": train["ear_iar"]["mfu"],
        "ear_iar_over_baseline_chunk": best["ear_iar"] / best["baseline"],
        "acot_over_pi05_chunk": best["ear_iar"] / pi05["chunk_ms"]["p50"],
    }
    met = {
        "ear_iar_chunk_ms": measured["ear_iar_chunk_ms"] <= TARGETS["ear_iar_chunk_ms_max"],
        "train_mfu": None if measured["train_mfu"] is None else measured["train_mfu"] >= TARGETS["train_mfu_min"],
        "ear_iar_over_baseline_chunk": measured["ear_iar_over_baseline_chunk"] <= TARGETS["ear_iar_over_baseline_chunk_max"],
        "acot_over_pi05_chunk": measured["acot_over_pi05_chunk"] <= TARGETS["acot_over_pi05_chunk_max"],
    }
    report = {
        "device": args.device, "preset": args.preset, "card": info, "torch": torch.__version__,
        "cuda": torch.version.cuda, "dtype": chunks["dtype"], "chunk_latency_batch1": latency,
        "recompiled_while_timing": chunks["recompiled_while_timing"], "train_step": train, "pi05": pi05,
        "measured": measured, "targets": TARGETS, "met": met,
    }  # fmt: skip
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(report, indent=2))
    print(json.dumps({"card": info["name"], "measured": measured, "met": met}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
