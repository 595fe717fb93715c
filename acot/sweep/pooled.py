"""Trials pooled over one parameter (``sweep.pool_over``: the training seed of an ablation grid).

One seed's 30 rollouts per task give a wide interval and seeds differ by more than it, so an ablation compares
variants over all their seeds: per group of the other parameters' values, the episodes of every complete trial
are added up per task and for the suite, with the suite's Wilson 95% interval over the pooled episodes, and
every pair of groups is marked by whether those intervals overlap. The counts come from each trial's rollout
summary (``trial_<root>/eval.json``), so only closed-loop evaluations pool; a trial without one is left out and
listed.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from itertools import combinations
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import TrialState

from acot.eval.metrics import wilson_interval
from acot.sweep.space import decode
from acot.sweep.study import finished_chains, trial_dir


@dataclass(frozen=True)
class Pool:
    group: tuple[tuple[str, Any], ...]  # the (stored) values of every parameter but the pooled one
    pooled: tuple[Any, ...]  # the pooled parameter's values (the seeds), in trial order
    trials: tuple[int, ...]
    per_task: dict[str, tuple[int, int]]  # task -> (successes, episodes)

    @property
    def successes(self) -> int:
        return sum(s for s, _ in self.per_task.values())

    @property
    def episodes(self) -> int:
        return sum(n for _, n in self.per_task.values())

    @property
    def rate(self) -> float:
        return self.successes / self.episodes

    @property
    def ci95(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.episodes)

    @property
    def label(self) -> str:
        return ", ".join(f"{k}={decode(v)}" for k, v in self.group)


def pools(study: optuna.Study, study_dir: Path, over: str) -> tuple[list[Pool], list[int]]:
    """Complete trials (each chain's last attempt) grouped by their other parameters, best pooled rate first.
    -> (the pools, complete trials left out because their directory holds no rollout summary)."""
    groups: dict[tuple, dict[str, Any]] = {}
    left_out = []
    for trial in sorted(finished_chains(study).values(), key=lambda t: t.number):
        if trial.state != TrialState.COMPLETE or over not in trial.params:
            continue
        per_task = _per_task(trial_dir(study_dir, trial) / "eval.json")
        if per_task is None:
            left_out.append(trial.number)
            continue
        key = tuple((k, v) for k, v in trial.params.items() if k != over)  # stored values: hashable
        entry = groups.setdefault(key, {"pooled": [], "trials": [], "per_task": {}})
        entry["pooled"].append(decode(trial.params[over]))
        entry["trials"].append(trial.number)
        for task, (s, n) in per_task.items():
            s0, n0 = entry["per_task"].get(task, (0, 0))
            entry["per_task"][task] = (s0 + s, n0 + n)
    out = [
        Pool(key, tuple(e["pooled"]), tuple(e["trials"]), dict(sorted(e["per_task"].items())))
        for key, e in groups.items()
    ]
    return sorted(out, key=lambda p: -p.rate), left_out


def _per_task(path: Path) -> dict[str, tuple[int, int]] | None:
    try:
        summary = json.loads(path.read_text())
        return {t: (int(v["successes"]), int(v["episodes"])) for t, v in summary["per_task"].items()}
    except (OSError, ValueError, KeyError, TypeError):
        return None


def overlaps(a: Pool, b: Pool) -> bool:
    (lo_a, hi_a), (lo_b, hi_b) = a.ci95, b.ci95
    return lo_a <= hi_b and lo_b <= hi_a


def markdown(found: list[Pool], left_out: list[int], over: str) -> list[str]:
    """The section of summary.md: a row per group (per-task successes, the suite with its interval)."""
    if not found:
        return []
    tasks = sorted({t for p in found for t in p.per_task})
    lines = [
        f"## Pooled over {over}",
        "",
        f"Complete trials grouped by their other parameters; episodes added up over `{over}`, Wilson 95% "
        "intervals over the pooled episodes.",
        "",
        "| group | " + over + " | trials | " + " | ".join(tasks) + " | suite (Wilson 95%) |",
        "|" + "---|" * (len(tasks) + 4),
    ]
    for p in found:
        cells = [f"{p.per_task[t][0]}/{p.per_task[t][1]}" if t in p.per_task else "" for t in tasks]
        lo, hi = p.ci95
        suite = f"{p.successes}/{p.episodes} = {100 * p.rate:.1f}% ({100 * lo:.1f}-{100 * hi:.1f}%)"
        seeds = ", ".join(str(v) for v in p.pooled)
        trials = ", ".join(str(t) for t in p.trials)
        lines.append(f"| {p.label} | {seeds} | {trials} | " + " | ".join(cells) + f" | {suite} |")
    apart = [f"{a.label} vs {b.label}" for a, b in combinations(found, 2) if not overlaps(a, b)]
    lines += ["", "Intervals that do not overlap: " + ("; ".join(apart) if apart else "none") + "."]
    if left_out:
        lines += [
            f"Left out (no rollout summary in their directory): trials {', '.join(map(str, left_out))}."
        ]
    return [*lines, ""]


def as_json(found: list[Pool], over: str) -> dict[str, Any]:
    return {
        "pool_over": over,
        "groups": [
            {
                "group": {k: decode(v) for k, v in p.group},
                over: list(p.pooled),
                "trials": list(p.trials),
                "per_task": {t: {"successes": s, "episodes": n} for t, (s, n) in p.per_task.items()},
                "successes": p.successes,
                "episodes": p.episodes,
                "success_rate": p.rate,
                "success_ci95": list(p.ci95),
                "overlaps": [q.label for q in found if q is not p and overlaps(p, q)],
            }
            for p in found
        ],
    }
