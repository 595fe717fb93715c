"""MLflow for a sweep: one parent run per study, one nested child run per trial (our own callback: Optuna's
MLflowCallback is deprecated for removal), the trial's training and evaluation runs nested under its child.

A child run carries the trial's sampled params (plain config paths), its intermediate values (the pruner's
metric, per step), every final metric of the trial (``train/...``, ``val/...``, ``eval/...``), its state and
the id of its training run (tag ``training_run_id``), so the MLflow compare view puts trials side by side.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from optuna.trial import FrozenTrial, TrialState

from acot.train import tracking as T

STATUS = {TrialState.COMPLETE: "FINISHED", TrialState.PRUNED: "KILLED", TrialState.FAIL: "FAILED"}


def study_run(
    uri: str,
    experiment: str,
    study_dir: Path,
    name: str,
    settings: Mapping[str, Any],
    tags: Mapping[str, str],
    parent: str | None = None,
) -> str:
    """The study's parent run (created once, recorded in ``<study>/mlflow_run.json``; a rerun continues it),
    nested under ``parent`` where given (a submitted job's run; a rerun under another job moves it there)."""
    return T.start_run(uri, experiment, study_dir, f"sweep {name}", settings, {**tags, "stage": "sweep"}, parent)


def trial_run(
    uri: str, experiment: str, parent: str, study: str, trial: FrozenTrial, tags: Mapping[str, str]
) -> str:
    """A child run for a trial that is about to start. -> its id."""
    from mlflow import MlflowClient
    from mlflow.entities import Param

    client = MlflowClient(uri)
    root, attempt = trial.user_attrs.get("root", trial.number), trial.user_attrs.get("attempt", 1)
    name = f"trial {root}" + (f" (attempt {attempt})" if attempt > 1 else "")
    run = client.create_run(
        T.experiment_id(client, experiment),
        run_name=name,
        tags={
            **tags,
            "stage": "trial",
            "mlflow.parentRunId": parent,
            "optuna.study": study,
            "optuna.trial": str(trial.number),
            "optuna.root": str(root),
            "optuna.attempt": str(attempt),
        },
    )
    params = [Param(k, str(v)) for k, v in trial.params.items()]
    if params:
        client.log_batch(run.info.run_id, params=params)
    return run.info.run_id


def finish_trial(
    uri: str,
    run_id: str,
    trial: FrozenTrial,
    metrics: Mapping[str, float],
    intermediate: tuple[str, float] | None,
    artifacts: list[tuple[str | None, Path]] = (),
) -> None:
    """Close a trial's child run with its results. ``intermediate``: (metric name, sign it was reported with)."""
    from mlflow import MlflowClient
    from mlflow.entities import Metric

    client = MlflowClient(uri)
    now = [0]

    def metric(key: str, value: float, step: int = 0) -> Metric:
        now[0] += 1
        return Metric(key, float(value), now[0], step)

    batch = [metric(k, v) for k, v in metrics.items() if _finite(v)]
    if intermediate is not None:
        name, sign = intermediate
        batch += [
            metric(f"intermediate/{name}", sign * v, s) for s, v in sorted(trial.intermediate_values.items())
        ]
    for i in range(0, len(batch), 1000):  # log_batch takes at most 1000 metrics per call
        client.log_batch(run_id, metrics=batch[i : i + 1000])
    client.set_tag(run_id, "optuna.state", trial.state.name)
    for key in ("fail_reason", "pruned_at_step", "training_run_id"):
        if trial.user_attrs.get(key) is not None:
            client.set_tag(run_id, key, str(trial.user_attrs[key])[:5000])
    if trial.duration is not None:
        client.log_metric(run_id, "trial_seconds", trial.duration.total_seconds())
    status = STATUS.get(trial.state, "KILLED")
    if str(trial.user_attrs.get("fail_reason", "")).startswith("interrupted"):
        status = "KILLED"
    T.finish_run(uri, run_id, artifacts, status=status)


def finish_study(uri: str, run_id: str, summary: Mapping[str, float], report_dir: Path) -> None:
    """The study's counts and best values on its parent run, the report as its artifacts."""
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    for key, value in summary.items():
        if _finite(value):
            client.log_metric(run_id, key, float(value))
    T.finish_run(uri, run_id, [("report", report_dir)] if report_dir.is_dir() else [])


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
