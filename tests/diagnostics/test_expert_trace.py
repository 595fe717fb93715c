"""scripts/diagnostics/expert_trace.py: the per-episode summary, and a short closed-loop trace of a tiny policy on Lift."""

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from acot.model.config import ConditioningConfig
from acot.model.policy import ACoTPolicy
from acot.model.presets import tiny
from acot.model.weights import save_policy

spec = importlib.util.spec_from_file_location(
    "expert_trace", Path(__file__).resolve().parents[2] / "scripts" / "diagnostics" / "expert_trace.py"
)
expert_trace = importlib.util.module_from_spec(spec)
spec.loader.exec_module(expert_trace)


def _step(phase, eef, gripper, dyaw=0.0):
    return {
        "phase": phase,
        "eef": eef,
        "object": [0.0, 0.0, 0.8],
        "policy": [0.1, 0.0, 0.0, 0.0, 0.0, dyaw, gripper],
        "expert": [0.0, 0.0, 0.0, 0.0, 0.0, 0.5, gripper],
    }


def test_summary_finds_the_first_close_and_the_phase_errors():
    steps = [
        _step("approach", [0.05, 0.0, 0.9], -1.0, dyaw=0.2),
        _step("descend", [0.01, -0.02, 0.81], -1.0),
        _step("grasp", [0.01, -0.02, 0.80], 1.0),
    ]
    row = expert_trace.summarize(steps, success=False)
    assert row["first_close_step"] == 2 and row["first_close_offset_cm"] == [1.0, -2.0, 0.0]
    assert row["position_error_by_phase"] == {"approach": 0.033, "descend": 0.033, "grasp": 0.033}
    assert row["first_yaw"] == [0.2, 0.5] and row["length"] == 3


def test_estimate_errors_over_chunk_starts_and_near_the_object():
    steps = [
        {**_step("approach", [0.10, 0.0, 0.8], -1.0), "estimate": [-0.09, 0.0, 0.0]},  # 10 cm off, 1 cm wrong
        _step("approach", [0.05, 0.0, 0.8], -1.0),  # inside a chunk: no estimate
        {**_step("descend", [0.02, 0.0, 0.8], -1.0), "estimate": [-0.02, 0.03, 0.0]},  # 2 cm off, 3 cm wrong
    ]
    row = expert_trace.summarize(steps, success=False)
    assert row["estimate_error_cm"] == [0.5, 1.5, 0.0]
    assert row["estimate_error_near_cm"] == [0.0, 3.0, 0.0]
    assert "estimate_error_cm" not in expert_trace.summarize(steps[1:2], success=False)  # no estimate


def test_trace_of_a_tiny_policy_on_lift(tmp_path, monkeypatch, capsys):
    torch.manual_seed(0)
    cfg = dataclasses.replace(
        tiny(),
        action_dim=7,
        state_dim=9,
        action_horizon=10,
        ref_horizon=15,
        conditioning=ConditioningConfig(kind="object_state", env_state_dim=6),
    )
    unit = lambda d: {"mean": [0.0] * d, "std": [1.0] * d}  # noqa: E731
    stats = {"state": unit(9), "actions": unit(7), "coarse_actions": unit(7), "env_state": unit(6)}
    policy = save_policy(tmp_path / "policy", ACoTPolicy(cfg), cfg, stats)
    out = tmp_path / "trace.json"
    argv = ["expert_trace", "--policy", str(policy), "--benchmark", "sim_lift", "--episodes", "3"]
    monkeypatch.setattr(sys, "argv", [*argv, "--max-steps", "7", "--output", str(out)])
    expert_trace.main()
    result = json.loads(out.read_text())
    assert result["episodes"] == 3 and result["successes"] == 0  # untrained, 7 steps
    assert [len(t["steps"]) for t in result["traces"]] == [7, 7, 7]  # chunks of 5: cut at the budget
    assert {s["phase"] for t in result["traces"] for s in t["steps"]} <= {"approach", "descend"}
    # the policy's estimate is recorded at each chunk's first step (replan 5: steps 0 and 5)
    assert [i for i, s in enumerate(result["traces"][0]["steps"]) if "estimate" in s] == [0, 5]
    assert all(len(t["estimate_error_cm"]) == 3 for t in result["traces"])
    assert result["first_yaw_correlation"] is None or -1 <= result["first_yaw_correlation"] <= 1
    with pytest.raises(SystemExit, match="not a policy directory"):
        monkeypatch.setattr(sys, "argv", ["expert_trace", "--policy", str(tmp_path)])
        expert_trace.main()
