"""benchmarks/gpu_check.sh on CPU at the tiny size (--quick): the same script the GPU call runs, so that call
cannot fail on a typo. It makes LeRobot's `pi` extra beside the locked venv on first use (cached), and its pi05
peer holds ~9 GB at that size (LeRobot fixes the 257k-token embeddings and SigLIP So400m)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.timeout(1500)
def test_gpu_check_dry_run_on_cpu(tmp_path):
    out = tmp_path / "check.json"
    proc = subprocess.Popen(["bash", "benchmarks/gpu_check.sh", "--device", "cpu", "--preset", "tiny", "--output",
                             str(out), "--quick"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)  # fmt: skip
    try:
        log, _ = proc.communicate(timeout=1400)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 0, log[-6000:]
    report = json.loads(out.read_text())
    assert report["device"] == "cpu" and report["preset"] == "tiny" and report["torch"]
    latency = report["chunk_latency_batch1"]
    assert set(latency) == {"baseline/none", "baseline/default", "ear_iar/none", "ear_iar/default"}
    assert all(r["p50_ms"] > 0 and r["p95_ms"] >= r["p50_ms"] for r in latency.values())
    assert report["recompiled_while_timing"] == 0
    assert set(report["train_step"]) == {"baseline", "ear_iar"}
    assert report["train_step"]["ear_iar"]["tflops_per_s"] > 0 and report["train_step"]["ear_iar"]["mfu"] is None
    assert report["pi05"]["chunk_ms"]["p50"] > 0 and report["pi05"]["size"] == "tiny"
    assert set(report["met"]) == set(report["measured"]) and report["targets"]["ear_iar_chunk_ms_max"] == 50.0


def test_gpu_check_refuses_unknown_options():
    result = subprocess.run(["bash", "benchmarks/gpu_check.sh", "--devise", "cuda"], cwd=ROOT, capture_output=True,
                            text=True, timeout=30)  # fmt: skip
    assert result.returncode == 2 and "unknown option --devise" in result.stderr
    assert shutil.which("bash")
