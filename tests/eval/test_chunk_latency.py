"""benchmarks/chunk_latency.py on tiny saved policies: every policy timed, the rows and ratios consistent."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from acot.model.config import model_config_from_dict
from acot.model.policy import ACoTPolicy
from acot.model.weights import save_policy
from tests.train.conftest import MODEL

module_spec = importlib.util.spec_from_file_location(
    "chunk_latency", Path(__file__).resolve().parents[2] / "benchmarks" / "chunk_latency.py"
)
chunk_latency = importlib.util.module_from_spec(module_spec)
module_spec.loader.exec_module(chunk_latency)

STATS = {
    "state": {"mean": np.zeros(8), "std": np.ones(8)},
    "actions": {"mean": np.zeros(7), "std": np.ones(7)},
    "coarse_actions": {"mean": np.zeros(7), "std": np.ones(7)},
}


def test_policies_timed_side_by_side(tmp_path, capsys):
    torch.manual_seed(0)
    base = model_config_from_dict({**MODEL, "image_size": 32})
    dirs = []
    for variant, ratio in (("baseline", 2), ("ear_iar", 1), ("ear_iar", 4)):
        cfg = dataclasses.replace(base, variant=variant, iar=dataclasses.replace(base.iar, kv_downsample_ratio=ratio))
        dirs.append(save_policy(tmp_path / f"{variant}_{ratio}", ACoTPolicy(cfg), cfg, STATS))
    out = tmp_path / "latency.json"
    args = [*map(str, dirs), "--benchmark", "sim", "--rounds", "4", "--warmup", "1", "--output", str(out)]
    assert chunk_latency.main(args) == 0
    result = json.loads(out.read_text())
    rows = result["policies"]
    assert [r["policy"] for r in rows] == [str(d) for d in dirs] and result["rounds"] == 4
    assert [(r["variant"], r["kv_downsample_ratio"]) for r in rows] == [
        ("baseline", None),
        ("ear_iar", 1),
        ("ear_iar", 4),
    ]
    for row in rows:
        assert 0 < row["p50_ms"] <= row["p95_ms"]
        assert row["p50_ratio"] == pytest.approx(row["p50_ms"] / rows[0]["p50_ms"])
    assert "ear_iar" in capsys.readouterr().out


def test_a_directory_that_is_not_a_policy_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        chunk_latency.main([str(tmp_path)])
