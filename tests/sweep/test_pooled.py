"""The report's trials pooled over the training seed (sweep.pool_over): per-variant sums of each trial's rollout
summary, Wilson intervals against the textbook formula, overlap, and what is left out (no Ray)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import optuna
import pytest
from optuna.distributions import CategoricalDistribution
from optuna.trial import TrialState, create_trial

from acot.configs import from_dict
from acot.sweep.config import SweepConfig
from acot.sweep.report import write_report

GRID = {
    "sampler": "grid",
    "params": {"model.variant": ["baseline", "ear_iar"], "train.seed": {"choices": [0, 1, 2]}},
    "objectives": [{"metric": "eval/success_rate", "direction": "maximize"}],
    "pool_over": "train.seed",
}
DISTRIBUTIONS = {
    "model.variant": CategoricalDistribution(["baseline", "ear_iar"]),
    "train.seed": CategoricalDistribution([0, 1, 2]),
}


def wilson(s: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    p = s / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return centre - half, centre + half


def _trial(study, study_dir: Path, variant, seed, per_task=None, state=TrialState.COMPLETE, root=None):
    number = len(study.trials)
    value = None
    if per_task is not None:
        value = sum(s for s, _ in per_task.values()) / sum(n for _, n in per_task.values())
        d = study_dir / f"trial_{number if root is None else root}"
        d.mkdir(parents=True, exist_ok=True)
        summary = {t: {"successes": s, "episodes": n} for t, (s, n) in per_task.items()}
        (d / "eval.json").write_text(json.dumps({"success_rate": value, "per_task": summary}))
    attrs = {"root": number if root is None else root, "attempt": 1 if root is None else 2}
    study.add_trial(
        create_trial(
            params={"model.variant": variant, "train.seed": seed},
            distributions=DISTRIBUTIONS,
            value=value if state == TrialState.COMPLETE else None,
            state=state,
            user_attrs=attrs,
        )
    )


def test_trials_pool_over_seeds_per_variant(tmp_path):
    study = optuna.create_study(study_name="t", direction="maximize")
    _trial(study, tmp_path, "baseline", 0, {"lift": (30, 30), "stack": (29, 30)})
    _trial(study, tmp_path, "ear_iar", 0, {"lift": (30, 30), "stack": (20, 30)})
    _trial(study, tmp_path, "baseline", 1, {"lift": (30, 30), "stack": (30, 30)})
    _trial(study, tmp_path, "ear_iar", 1, state=TrialState.FAIL)  # failed: not pooled
    _trial(study, tmp_path, "ear_iar", 1, {"lift": (29, 30), "stack": (22, 30)}, root=3)  # its second attempt
    _trial(study, tmp_path, "baseline", 2, {"lift": (30, 30)})
    (tmp_path / "trial_5" / "eval.json").unlink()  # complete, but its rollout summary is gone: listed
    cfg = from_dict(SweepConfig, GRID, "sweep")
    write_report(study, cfg, tmp_path / "report", lambda t: {})

    pooled = json.loads((tmp_path / "report" / "pooled.json").read_text())
    groups = {g["group"]["model.variant"]: g for g in pooled["groups"]}
    assert [g["group"]["model.variant"] for g in pooled["groups"]] == ["baseline", "ear_iar"]  # best first
    base, both = groups["baseline"], groups["ear_iar"]
    assert base["train.seed"] == [0, 1] and base["trials"] == [0, 2]
    assert base["per_task"] == {
        "lift": {"successes": 60, "episodes": 60},
        "stack": {"successes": 59, "episodes": 60},
    }
    assert both["train.seed"] == [0, 1] and both["trials"] == [1, 4]
    assert (both["successes"], both["episodes"]) == (101, 120)
    for g in (base, both):
        assert g["success_ci95"] == pytest.approx(wilson(g["successes"], g["episodes"]), abs=1e-12)
    assert base["success_ci95"][0] > both["success_ci95"][1]  # 119/120 vs 101/120 apart
    assert base["overlaps"] == [] and both["overlaps"] == []

    summary = (tmp_path / "report" / "summary.md").read_text()
    assert "## Pooled over train.seed" in summary
    assert "| model.variant=baseline | 0, 1 | 0, 2 | 60/60 | 59/60 | 119/120 = 99.2%" in summary
    assert "do not overlap: model.variant=baseline vs model.variant=ear_iar." in summary
    assert "Left out (no rollout summary in their directory): trials 5." in summary


def test_overlapping_groups_are_said_to_overlap(tmp_path):
    study = optuna.create_study(study_name="t", direction="maximize")
    _trial(study, tmp_path, "baseline", 0, {"lift": (27, 30)})
    _trial(study, tmp_path, "ear_iar", 0, {"lift": (25, 30)})
    write_report(study, from_dict(SweepConfig, GRID, "sweep"), tmp_path / "report", lambda t: {})
    groups = json.loads((tmp_path / "report" / "pooled.json").read_text())["groups"]
    assert [g["overlaps"] for g in groups] == [["model.variant=ear_iar"], ["model.variant=baseline"]]
    assert "Intervals that do not overlap: none." in (tmp_path / "report" / "summary.md").read_text()


def test_pool_over_must_be_a_searched_parameter():
    with pytest.raises(ValueError, match=r"sweep.pool_over='train.steps' is not one of sweep.params"):
        from_dict(SweepConfig, {**GRID, "pool_over": "train.steps"}, "sweep")
