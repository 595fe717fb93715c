"""The sweep's driver loop: ask the study for trials, start each as a Ray task, tell the study how it ended.

Up to ``sweep.parallel`` trials are in flight; each also waits for its own Ray resources (its training's
workers), so a small cluster runs fewer at once. How a trial is started and closed (composing its config,
its MLflow run) is the caller's (``pipelines/sweep.py``); the states are the driver's:

- COMPLETE: the trial returned every objective metric;
- PRUNED: its training stopped on the pruner's word (``pruned_at_step``);
- FAIL: its config is invalid (``fail_reason: invalid: ...``, recorded when sampled, never started), it raised
  (an exception, a killed worker, a NaN loss), or it lacks an objective metric. The sweep goes on; a failed
  chain gets another attempt while ``sweep.retries`` allows.

Ctrl-C cancels the trials in flight and records them ``interrupted``; a rerun resumes them.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from acot.sweep.config import SweepConfig
from acot.sweep.report import last_line
from acot.sweep.space import label, suggest
from acot.sweep.study import INTERRUPTED, INVALID, budget_used, chains, fail_trial, queue_next_attempt

log = logging.getLogger(__name__)


class InvalidTrial(ValueError):
    """A sampled combination that cannot run (e.g. an IAR group size that does not divide the depth)."""


@dataclass
class Running:
    trial: optuna.Trial
    ref: Any  # ray.ObjectRef of the trial's task
    started: float


@dataclass
class Callbacks:
    # (trial, its params) -> the trial's running Ray task (an ObjectRef); raises InvalidTrial for a combination
    # that cannot run, before anything is started
    start: Callable[[optuna.Trial, dict[str, Any]], Any]
    # (the finished trial, the task's result or None) -> None: close its MLflow run, ...
    finish: Callable[[FrozenTrial, dict[str, Any] | None], None]
    # after each finished trial: refresh the report
    progress: Callable[[], None] = lambda: None


def run(study: optuna.Study, cfg: SweepConfig, n_trials: int, callbacks: Callbacks) -> None:
    import ray

    running: dict[Any, Running] = {}
    try:
        while True:
            while len(running) < cfg.parallel and _has_work(study, n_trials):
                item = _start(study, cfg, callbacks)
                if item is not None:
                    running[item.ref] = item
            if not running:
                return
            done, _ = ray.wait(list(running), num_returns=1)
            item = running.pop(done[0])
            _finish(study, cfg, item, callbacks, n_trials, len(running))
    except KeyboardInterrupt:
        for item in running.values():
            ray.cancel(item.ref, force=True)
            fail_trial(study, item.trial._trial_id, f"{INTERRUPTED}: the sweep was stopped (Ctrl-C)")
            callbacks.finish(study._storage.get_trial(item.trial._trial_id), None)
        log.warning(
            "sweep stopped: %d trials recorded interrupted; rerun the command to resume", len(running)
        )
        raise


def _has_work(study: optuna.Study, n_trials: int) -> bool:
    waiting = study.get_trials(deepcopy=False, states=(TrialState.WAITING,))
    return bool(waiting) or budget_used(study) < n_trials


def _start(study: optuna.Study, cfg: SweepConfig, callbacks: Callbacks) -> Running | None:
    trial = study.ask()
    if "root" not in trial.user_attrs:
        trial.set_user_attr("root", trial.number)
        trial.set_user_attr("attempt", 1)
    params = suggest(trial, cfg)
    try:
        ref = callbacks.start(trial, params)
    except InvalidTrial as e:
        reason = f"{INVALID}: {e}"
        trial.set_user_attr("fail_reason", reason)
        study.tell(trial, state=TrialState.FAIL)
        log.warning("trial %d (%s) INVALID: %s", trial.number, label(params), e)
        callbacks.finish(study._storage.get_trial(trial._trial_id), None)
        return None
    log.info("trial %d started: %s", trial.number, label(params))
    return Running(trial, ref, time.perf_counter())


def _finish(
    study: optuna.Study, cfg: SweepConfig, item: Running, callbacks: Callbacks, n_trials: int, in_flight: int
) -> None:
    import ray

    trial, result, error = item.trial, None, None
    try:
        result = ray.get(item.ref)
    except Exception as e:  # the task raised, or its worker died: the trial failed, the sweep goes on
        error = _error_text(e)
    values: list[float] | None = None
    if result is not None and result.get("training_run_id"):
        trial.set_user_attr("training_run_id", result["training_run_id"])
    if error is None and result.get("pruned_at_step") is not None:
        trial.set_user_attr("pruned_at_step", int(result["pruned_at_step"]))
        study.tell(trial, state=TrialState.PRUNED)
    elif error is None:
        metrics = result.get("metrics", {})
        missing = [o.metric for o in cfg.objectives if o.metric not in metrics]
        if missing:
            available = ", ".join(sorted(metrics))
            error = f"the trial produced no {missing[0]} (sweep.objectives); it has: {available}"
        else:
            values = [float(metrics[o.metric]) for o in cfg.objectives]
            if not all(math.isfinite(v) for v in values):
                error, values = f"objective values {values} are not finite", None
    if error is not None:
        trial.set_user_attr("fail_reason", error[-4000:])
        study.tell(trial, state=TrialState.FAIL)
    elif values is not None:
        study.tell(trial, values)
    frozen = study._storage.get_trial(trial._trial_id)
    callbacks.finish(frozen, result)
    retried = error is not None and queue_next_attempt(study, chains(study)[frozen.user_attrs["root"]], cfg)
    log.info(_progress(study, cfg, frozen, time.perf_counter() - item.started, n_trials, in_flight, retried))
    callbacks.progress()


def _error_text(error: Exception) -> str:
    """The useful end of a Ray error: the last lines of the remote traceback, not Ray's wrapper."""
    lines = [line for line in str(error).strip().splitlines() if line.strip()]
    return "\n".join(lines[-12:]) if lines else type(error).__name__


def _progress(
    study: optuna.Study,
    cfg: SweepConfig,
    trial: FrozenTrial,
    seconds: float,
    n_trials: int,
    in_flight: int,
    retried: bool,
) -> str:
    what = trial.state.name
    if trial.state == TrialState.COMPLETE:
        what += " " + ", ".join(f"{o.metric}={v:.4g}" for o, v in zip(cfg.objectives, trial.values))
    elif trial.state == TrialState.PRUNED:
        what += f" at step {trial.user_attrs.get('pruned_at_step')}"
    else:
        what += ": " + last_line(str(trial.user_attrs.get("fail_reason", "")))[:200]
        what += " (another attempt queued)" if retried else ""
    best = ""
    complete = study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,))
    if complete and len(cfg.objectives) == 1:
        b = study.best_trial
        best = f" | best {cfg.objectives[0].metric}={b.value:.4g} (trial {b.number})"
    elif complete:
        best = f" | Pareto front of {len(study.best_trials)}"
    finished = sum(1 for chain in chains(study).values() if chain[-1].state.is_finished())
    return (
        f"trial {trial.number} ({label(trial.params)}) {what} in {seconds / 60:.1f} min{best} | "
        f"{finished}/{n_trials} done, {in_flight} running"
    )
