"""The Optuna study of a sweep: its storage, its lock, and the bookkeeping that makes a rerun resume it.

A sweep's trials form *chains*: a trial that was interrupted (the sweep stopped or killed) or failed with
retries left is followed by another attempt with the same parameters, which reuses the first attempt's
directory (``trial_<root>``) and so resumes its training from the checkpoints there. A chain counts once
towards ``sweep.n_trials``, with the state of its last attempt: nothing is lost or counted twice.

User attributes Optuna keeps per trial: ``root`` (the chain's first trial number), ``attempt`` (1, 2, ...),
``fail_reason`` (``interrupted: ...``, ``invalid: ...`` or the error), ``mlflow_run_id``, ``pruned_at_step``.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import optuna
from optuna.trial import FrozenTrial, TrialState

from acot.sweep.config import PrunerConfig, SweepConfig
from acot.sweep.space import grid_points, storable_params

log = logging.getLogger(__name__)

JOURNAL = "study.journal"
LOCK = "sweep.lock"
INTERRUPTED = "interrupted"
INVALID = "invalid"


def storage_url(cfg: SweepConfig, study_dir: Path) -> str:
    """The storage a study lives in: an RDB URL as given, else the path of its journal file."""
    if cfg.storage:
        if cfg.storage.startswith("sqlite:///") and not cfg.storage.startswith("sqlite:////"):
            raise ValueError(
                f"sweep.storage={cfg.storage} is relative: trials run in other processes (and on a cluster, "
                "other machines), so give an absolute path (four slashes: sqlite:////abs/path/optuna.db)"
            )
        return cfg.storage
    return str((study_dir / JOURNAL).resolve())


def open_storage(url: str) -> optuna.storages.BaseStorage:
    """A journal file (a path) or an RDB (a URL); the same call in the driver and in the training workers."""
    if "://" in url:
        return optuna.storages.RDBStorage(url)
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    Path(url).parent.mkdir(parents=True, exist_ok=True)
    return JournalStorage(JournalFileBackend(url))


def build_pruner(cfg: PrunerConfig) -> optuna.pruners.BasePruner:
    P = optuna.pruners
    median = dict(
        n_startup_trials=cfg.n_startup_trials,
        n_warmup_steps=cfg.n_warmup_steps,
        interval_steps=cfg.interval_steps,
    )
    if cfg.kind == "none":
        return P.NopPruner()
    if cfg.kind == "median":
        return P.MedianPruner(**median)
    if cfg.kind == "percentile":
        return P.PercentilePruner(cfg.percentile, **median)
    if cfg.kind == "successive_halving":
        return P.SuccessiveHalvingPruner(min_resource=cfg.min_resource, reduction_factor=cfg.reduction_factor)
    if cfg.kind == "hyperband":
        return P.HyperbandPruner(
            min_resource=1 if cfg.min_resource == "auto" else cfg.min_resource,
            max_resource=cfg.max_resource,
            reduction_factor=cfg.reduction_factor,
        )
    if cfg.kind == "patient":
        return P.PatientPruner(P.MedianPruner(**median), patience=cfg.patience, min_delta=cfg.min_delta)
    sign = -1.0 if cfg.direction == "minimize" else 1.0  # thresholds are given in the metric's own sign
    bounds = [None if b is None else b * sign for b in (cfg.lower, cfg.upper)]
    lower, upper = bounds if sign > 0 else bounds[::-1]
    return P.ThresholdPruner(lower=lower, upper=upper, n_warmup_steps=cfg.n_warmup_steps)


def build_sampler(cfg: SweepConfig) -> optuna.samplers.BaseSampler:
    S = optuna.samplers
    if cfg.sampler == "tpe":
        return S.TPESampler(seed=cfg.seed)
    if cfg.sampler == "nsga2":
        return S.NSGAIISampler(seed=cfg.seed)
    # grid: every point is enqueued in order (grid_points), so the sampler only ever replays them
    return S.RandomSampler(seed=cfg.seed)


def load(cfg: SweepConfig, name: str, storage: str) -> optuna.Study:
    return optuna.create_study(
        study_name=name,
        storage=open_storage(storage),
        sampler=build_sampler(cfg),
        pruner=build_pruner(cfg.pruner),
        directions=cfg.directions,
        load_if_exists=True,
    )


def check_same_experiment(study: optuna.Study, fingerprint: dict[str, Any]) -> None:
    """A rerun must be the same experiment: same space, objectives and base overrides."""
    saved = study.user_attrs.get("fingerprint")
    if saved is None:
        study.set_user_attr("fingerprint", fingerprint)
        return
    if saved != json.loads(json.dumps(fingerprint)):
        diff = [k for k in sorted(set(saved) | set(fingerprint)) if saved.get(k) != fingerprint.get(k)]
        raise ValueError(
            f"study {study.study_name} was started with a different {diff[0]} ({saved.get(diff[0])!r}, now "
            f"{fingerprint.get(diff[0])!r}); rerun it with the same settings to resume it, or name a new study "
            "with sweep.study=<name>"
        )


@contextmanager
def driver_lock(study_dir: Path) -> Iterator[None]:
    """One driver per study: a second `acot sweep` of the same study fails instead of racing the first. The
    lock dies with its process, so a killed sweep leaves nothing to clean up."""
    study_dir.mkdir(parents=True, exist_ok=True)
    path = study_dir / LOCK
    handle = path.open("a+")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.seek(0)
        raise ValueError(
            f"another acot sweep drives this study ({handle.read().strip() or 'unknown process'}, lock "
            f"{path}); wait for it, or stop it (Ctrl-C) and rerun to resume"
        ) from None
    handle.seek(0)
    handle.truncate()
    handle.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
    handle.flush()
    try:
        yield
    finally:
        fcntl.flock(handle, fcntl.LOCK_UN)
        handle.close()


def fail_trial(study: optuna.Study, trial_id: int, reason: str) -> None:
    """Record an unfinished trial as FAIL with its reason (a trial already finished is left as it is)."""
    storage = study._storage
    try:
        storage.set_trial_user_attr(trial_id, "fail_reason", reason)
        storage.set_trial_state_values(trial_id, TrialState.FAIL)
    except optuna.exceptions.UpdateFinishedTrialError:
        pass


def recover(study: optuna.Study, cfg: SweepConfig) -> list[FrozenTrial]:
    """After acquiring the lock: trials still RUNNING belong to a sweep that was stopped or killed. Mark them
    FAIL (``interrupted``), then queue the next attempt of every chain that should go on, and (grid) every
    point the study does not hold yet. -> the trials marked interrupted now."""
    stale = study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
    for trial in stale:
        fail_trial(study, trial._trial_id, f"{INTERRUPTED}: the sweep driving it stopped")
    queued = sum(queue_next_attempt(study, chain, cfg) for chain in chains(study).values())
    if cfg.sampler == "grid":  # the points in order, up to sweep.n_trials (a later, larger budget adds more)
        points = grid_points(cfg)
        limit = len(points) if cfg.n_trials is None else min(len(points), cfg.n_trials)
        held = [trial_params(t) for t in study.get_trials(deepcopy=False)]
        for point in points:
            if budget_used(study) >= limit:
                break
            if storable_params(point) not in held:
                study.enqueue_trial(storable_params(point))
    if stale or queued:
        log.info("study %s: %d interrupted trials, %d attempts queued", study.study_name, len(stale), queued)
    return stale


def trial_params(trial: FrozenTrial) -> dict[str, Any]:
    """A trial's params; for one still queued (WAITING), the params it was enqueued with."""
    return dict(trial.params) or dict(trial.system_attrs.get("fixed_params", {}))


def queue_next_attempt(study: optuna.Study, chain: list[FrozenTrial], cfg: SweepConfig) -> bool:
    """Queue another attempt of a chain whose last trial failed, where it should go on. -> whether it did."""
    last = chain[-1]
    if last.state != TrialState.FAIL:
        return False
    reason = str(last.user_attrs.get("fail_reason", ""))
    if reason.startswith(INVALID):
        return False
    if reason.startswith(INTERRUPTED):
        if not cfg.resume_interrupted:
            return False
    else:
        failures = [t for t in chain if not str(t.user_attrs.get("fail_reason", "")).startswith(INTERRUPTED)]
        if len(failures) > cfg.retries:
            return False
    root = int(last.user_attrs.get("root", last.number))
    study.enqueue_trial(dict(last.params), user_attrs={"root": root, "attempt": len(chain) + 1})
    return True


def chains(study: optuna.Study) -> dict[int, list[FrozenTrial]]:
    """Trials grouped by chain (root number), attempts in order."""
    out: dict[int, list[FrozenTrial]] = {}
    for trial in sorted(study.get_trials(deepcopy=False), key=lambda t: t.number):
        out.setdefault(int(trial.user_attrs.get("root", trial.number)), []).append(trial)
    return out


def budget_used(study: optuna.Study) -> int:
    """Chains started (finished, running or queued): what counts towards ``sweep.n_trials``."""
    return len(chains(study))


def trial_dir(study_dir: Path, trial: optuna.Trial | FrozenTrial) -> Path:
    """A trial's directory: its chain's (``trial_<root>``), so a further attempt resumes the first one's run."""
    return Path(study_dir) / f"trial_{trial.user_attrs.get('root', trial.number)}"


def finished_chains(study: optuna.Study) -> dict[int, FrozenTrial]:
    """Each chain's last attempt, where it is finished and no further attempt is queued or running."""
    done = {}
    for root, chain in chains(study).items():
        last = chain[-1]
        if last.state.is_finished():
            done[root] = last
    return done
