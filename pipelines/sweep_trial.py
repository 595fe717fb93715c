"""One trial of a sweep, run as a Ray task: `acot train` with the trial's overrides, then its evaluation
(`acot rollout` on a simulated benchmark, `acot openloop` on a real-robot dataset), in the trial's directory:

    <study>/trial_<root>/run/         the training run (policy/, checkpoints/, history.jsonl, metrics.json)
    <study>/trial_<root>/rollout/     the rollout's episode log, videos and chart (eval.json: its metrics)
    <study>/trial_<root>/trial.json   the trial's overrides and every metric it produced
    <study>/trial_<root>/trial.log    this task's log

A further attempt of the same trial (after an interruption or a failure) reuses the directory, so its
training resumes from the checkpoints there and its rollout from its episode log.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from acot.jsonio import write_json

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrialTask:
    overrides: tuple[str, ...]  # the sweep's base overrides + the trial's params + its MLflow parent
    trial_dir: str
    evaluate: str  # rollout | openloop | none
    pruning: Any = None  # acot.sweep.pruning.OptunaPruning, or None


def run_trial(task: TrialTask) -> dict[str, Any]:
    """-> {"metrics": {"train/...", "val/...", "eval/...": value}, "pruned_at_step", "training_run_id"}."""
    from pipelines import openloop, rollout, train
    from pipelines.cli import compose
    from pipelines.common import log_to_file

    trial_dir = Path(task.trial_dir)
    trial_dir.mkdir(parents=True, exist_ok=True)
    with log_to_file(trial_dir / "trial.log"):
        run_dir = trial_dir / "run"
        cfg = compose([*task.overrides, f"output={run_dir}"])
        trained = train.run(cfg, pruning=task.pruning)
        metrics = {f"train/{k}": v for k, v in trained.items() if _number(v)}
        metrics.update(_last_validation(run_dir))
        result = {
            "metrics": metrics,
            "pruned_at_step": trained.get("pruned_at_step"),
            "training_run_id": trained.get("mlflow_run_id"),
        }
        if result["pruned_at_step"] is None and task.evaluate != "none":
            out = trial_dir / "eval.json"
            common = [*task.overrides, f"policy={run_dir / 'policy'}", f"output={out}"]
            if task.evaluate == "rollout":
                scores = rollout.flat_metrics(
                    rollout.evaluate(compose([*common, f"rollout.dir={trial_dir / 'rollout'}"]))
                )
            else:
                scores = openloop.flat_metrics(openloop.evaluate(compose(common)))
            metrics.update({f"eval/{k}": v for k, v in scores.items()})
        write_json(trial_dir / "trial.json", {"overrides": list(task.overrides), **result})
        return result


def _last_validation(run_dir: Path) -> dict[str, float]:
    """The last value of every validation metric of the run (its EMA weights at the final or pruned step)."""
    from acot.train.tracking import read_history

    return {
        k: series[-1][1] for k, series in read_history(run_dir).items() if k.startswith("val/") and series
    }


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
