"""An Optuna sweep on Ray: `acot sweep benchmark=<b> sweep=<space> dataset=<LeRobot root> stats=<json>
[sweep.n_trials=N] [sweep.parallel=K] [any train / recipe / rollout override]`.

One study per (benchmark, search space), named ``<benchmark>-<space>`` (``sweep.study=`` names another), in
``sweeps/<study>/``: its journal (or ``sweep.storage=<RDB URL>``), one directory per trial, and ``report/``
(summary.md, best.yaml, plots). Each trial is `acot train` + its evaluation with the command's overrides and
the trial's values of the space's config paths, as a Ray task; its training's workers request their own
resources (``ray.num_workers``, ``ray.cpus_per_worker``, ``ray.use_gpu``). Running the same command again
resumes the study: finished trials are kept, interrupted ones resume from their checkpoints. MLflow: a
parent run per study, a child per trial (docs/sweeps.md).
"""

from __future__ import annotations

import logging
import signal
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from acot.configs import from_dict
from acot.sweep.config import SweepConfig
from pipelines.common import log_to_file, plain

log = logging.getLogger(__name__)

# Set by the sweep for each trial; the command line must leave them to it (`mlflow.parent=` on the command
# line nests the study's run, e.g. under a submitted job's, and each trial's runs under the trial's).
PER_TRIAL = ("output", "policy", "report", "rollout.dir")
# Overrides that do not change what a trial learns or scores (resources, tracking): free to differ on a rerun.
NOT_EXPERIMENT = ("ray.", "mlflow.", "sweep.", "sweep=", "rollout.workers")


def _key(override: str) -> str:
    return override.lstrip("+~").partition("=")[0]


def run_overrides(overrides: list[str]) -> int:
    from pipelines.cli import compose

    cfg = compose(overrides)
    if cfg.get("sweep") is None:
        from pipelines.cli import CONFIG_DIR

        spaces = sorted(p.stem for p in (CONFIG_DIR / "sweep").glob("*.yaml"))
        raise ValueError(f"pick a search space: sweep=<name> (configs/sweep/: {', '.join(spaces)})")
    sweep = from_dict(SweepConfig, plain(cfg.sweep), "sweep")
    base = [o for o in overrides if _key(o) not in ("sweep", "mlflow.parent") and not _key(o).startswith("sweep.")]
    for o in base:
        if _key(o) in PER_TRIAL:
            raise ValueError(
                f"acot sweep sets {_key(o)}= for every trial (sweeps/<study>/trial_<n>/); drop {o!r}"
            )
    return Sweep(cfg, sweep, base).run()


class Sweep:
    def __init__(self, cfg: DictConfig, sweep: SweepConfig, base: list[str]):
        from acot.sweep import study as S

        self.cfg, self.sweep, self.base = cfg, sweep, base
        self.name = sweep.study_name(str(cfg.benchmark.name))
        self.dir = Path(sweep.dir).expanduser().resolve() / self.name
        self.storage = S.storage_url(sweep, self.dir)
        self.archive = Path(sweep.archive).expanduser().resolve() / self.name if sweep.archive else None
        if self.archive is not None:
            from acot.sweep.archive import check_dest

            check_dest(self.dir, self.archive)
        self.evaluate = _evaluation(cfg, sweep)
        self._check_base()

    def _check_base(self) -> None:
        """The command without any trial's values must be a runnable training: a missing dataset or a typo
        is the user's to fix, not a reason to record every trial failed."""
        from pipelines.cli import compose
        from pipelines.train import build_job

        build_job(compose([*self.base, f"output={self.dir / 'trial_check'}"]))
        for objective in self.sweep.objectives:
            group = objective.metric.split("/", 1)[0]
            if group == "eval" and self.evaluate == "none":
                raise ValueError(
                    f"sweep.objectives: {objective.metric} needs an evaluation; sweep.evaluate=none"
                )
            if group not in ("eval", "val", "train"):
                raise ValueError(
                    f"sweep.objectives: {objective.metric} is not an eval/, val/ or train/ metric"
                )

    def fingerprint(self) -> dict[str, Any]:
        from acot.configs import to_dict

        keep = {
            k: v for k, v in to_dict(self.sweep).items() if k in ("params", "points", "objectives", "sampler")
        }
        experiment = sorted(o for o in self.base if not _key(o).startswith(NOT_EXPERIMENT))
        return {**keep, "pruner": self.sweep.pruner.kind, "overrides": experiment, "evaluate": self.evaluate}

    def n_trials(self) -> int:
        from acot.sweep.space import grid_points

        if self.sweep.sampler == "grid":
            points = len(grid_points(self.sweep))
            return points if self.sweep.n_trials is None else min(points, self.sweep.n_trials)
        return int(self.sweep.n_trials)

    def run(self) -> int:
        import ray

        from acot.sweep import driver as D
        from acot.sweep import study as S
        from acot.train.ray_trainer import runtime_env
        from pipelines.tracking import run_tags, tracking_config

        self.tracking = tracking = tracking_config(self.cfg)
        self.uri, self.experiment = tracking.tracking_uri, tracking.experiment
        self.tags = run_tags(self.cfg, "sweep")
        address = self.cfg.ray.get("address") if self.cfg.get("ray") else None
        address = None if address in (None, "???") else str(address)
        if address and "://" not in self.storage:
            log.warning(
                "sweep on the cluster %s with a journal file (%s): safe only while every trial runs on this "
                "host; give sweep.storage=postgresql://... for trials on other nodes",
                address,
                redact(self.storage),
            )
        # the sweep's own lines (study, trial starts and ends) also in the study's directory, across reruns
        with S.driver_lock(self.dir), log_to_file(self.dir / "sweep.log", "pipelines.sweep", "acot.sweep"):
            self.study = S.load(self.sweep, self.name, self.storage)
            S.check_same_experiment(self.study, self.fingerprint())
            for trial in S.recover(self.study, self.sweep):
                self._close_run(self.study._storage.get_trial(trial._trial_id), None)
            self.parent = self._parent_run()
            n = self.n_trials()
            log.info(
                "study %s (%s): %d trials, %d in parallel, storage %s",
                self.name,
                self.sweep.sampler,
                n,
                self.sweep.parallel,
                redact(self.storage),
            )
            env = runtime_env(local=address is None)
            ray.init(address=address or "local", runtime_env=env, include_dashboard=False)
            previous = signal.signal(signal.SIGTERM, _interrupt)  # a stopped job / scancel: as Ctrl-C
            try:
                D.run(self.study, self.sweep, n, D.Callbacks(self._start, self._close_run, self._report))
            except KeyboardInterrupt:
                self._report()
                return 130
            finally:
                signal.signal(signal.SIGTERM, previous)
                ray.shutdown()
            summary = self._report()
            from acot.sweep.tracking import finish_study

            finish_study(self.uri, self.parent, summary, self.dir / "report")
            report = self.dir / "report" / "summary.md"
            log.info("study %s: %s; report %s", self.name, _counts(summary), report)
            self._archive()  # the log's last line too
        return 0

    # -- trials --------------------------------------------------------------------------------------------

    def _start(self, trial, params: dict[str, Any]):
        import ray

        from acot.sweep import study as S
        from acot.sweep.driver import InvalidTrial
        from acot.sweep.pruning import OptunaPruning
        from acot.sweep.tracking import trial_run
        from pipelines.sweep_trial import TrialTask, run_trial

        overrides = [*self.base, *_param_overrides(params), "mlflow.registry=false"]
        trial_dir = S.trial_dir(self.dir, trial)
        try:
            self._validate(overrides, trial_dir)
        except InvalidTrial:
            raise
        except Exception as e:  # any config error of this combination: recorded with the trial
            raise InvalidTrial(str(e).strip().splitlines()[0]) from e
        run_id = trial_run(self.uri, self.experiment, self.parent, self.name, trial, self.tags)
        trial.set_user_attr("mlflow_run_id", run_id)
        pruning = None
        if self.sweep.pruner.kind != "none":
            pruning = OptunaPruning(
                self.storage, self.name, trial._trial_id, self.sweep.pruner, self.sweep.prune_sign
            )
        task = TrialTask((*overrides, f"mlflow.parent={run_id}"), str(trial_dir), self.evaluate, pruning)
        # num_cpus=0: the task only drives; its training's workers hold the CPUs. No Ray-level retries: a
        # further attempt is the study's decision (sweep.retries), recorded as a trial of its own.
        return ray.remote(run_trial).options(num_cpus=0, max_retries=0).remote(task)

    def _validate(self, overrides: list[str], trial_dir: Path) -> None:
        from pipelines.cli import compose
        from pipelines.train import build_job

        build_job(compose([*overrides, f"output={trial_dir / 'run'}"]))

    def _close_run(self, trial, result: dict[str, Any] | None) -> None:
        from acot.sweep import study as S
        from acot.sweep.tracking import finish_trial

        run_id = trial.user_attrs.get("mlflow_run_id")
        if run_id is None:  # an invalid combination: no run was started; record it as a failed child
            from acot.sweep.tracking import trial_run

            run_id = trial_run(self.uri, self.experiment, self.parent, self.name, trial, self.tags)
        metrics = (result or {}).get("metrics", {})
        intermediate = None
        if self.sweep.pruner.kind != "none":
            intermediate = (self.sweep.pruner.metric, self.sweep.prune_sign)
        trial_dir = S.trial_dir(self.dir, trial)
        artifacts = [(None, trial_dir / "trial.json"), (None, trial_dir / "trial.log")]
        finish_trial(self.uri, run_id, trial, metrics, intermediate, [a for a in artifacts if a[1].is_file()])

    # -- results -------------------------------------------------------------------------------------------

    def _parent_run(self) -> str:
        from acot.configs import to_dict
        from acot.sweep.tracking import study_run

        storage = redact(self.storage)  # an RDB password never reaches MLflow
        settings = {
            "sweep": {**to_dict(self.sweep), "storage": storage},
            "overrides": " ".join(redact(o) for o in self.base),
        }
        tags = {**self.tags, "optuna.study": self.name, "optuna.storage": storage}
        from pipelines.tracking import parent_run

        parent = parent_run(self.cfg, self.tracking, self.tags)  # the command line's mlflow.parent
        return study_run(self.uri, self.experiment, self.dir, self.name, settings, tags, parent)

    def _report(self) -> dict[str, float]:
        from acot.sweep.report import write_report

        summary = write_report(self.study, self.sweep, self.dir / "report", self._best_config)
        self._archive()
        return summary

    def _archive(self) -> None:
        if self.archive is None:
            return
        from acot.sweep.archive import export

        try:
            export(self.dir, self.archive)
        except (OSError, ValueError) as e:  # the study itself is safe in sweeps/: warn each time, go on
            log.warning("sweep.archive: could not copy the study's records to %s: %s", self.archive, e)

    def _best_config(self, trial) -> dict[str, Any]:
        """best.yaml: the benchmark, the recipe, the command's training overrides and the trial's values, as
        plain paths: `acot train @best.yaml dataset=... stats=... output=...` trains the trial again."""
        import yaml

        from acot.sweep.space import decode

        out: dict[str, Any] = {"benchmark": str(self.cfg.benchmark.name), "recipe": str(self.cfg.recipe)}
        for o in self.base:
            key, _, value = o.lstrip("+~").partition("=")
            if key in ("benchmark", "recipe", "dataset", "stats") or key.startswith(
                ("rollout", "serve", "mlflow")
            ):
                continue
            try:
                out[key] = yaml.safe_load(value)
            except yaml.YAMLError:
                out[key] = value
        out.update({k: decode(v) for k, v in trial.params.items()})
        return out


def redact(text: str) -> str:
    """An RDB URL's password never reaches a log or MLflow: postgresql://user:***@host/db."""
    import re

    return re.sub(r"(://[^:/@\s]+):[^@\s]+@", r"\1:***@", text)


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _param_overrides(params: dict[str, Any]) -> list[str]:
    """Hydra overrides setting each searched path; a group (``recipe``, ``model``) selects that option."""
    from pipelines.cli import hydra_value

    return [f"{path}={hydra_value(value)}" for path, value in params.items()]


def _evaluation(cfg: DictConfig, sweep: SweepConfig) -> str:
    if sweep.evaluate != "auto":
        return sweep.evaluate
    from pipelines.rollout import REAL_ROBOT

    env = (cfg.get("rollout") or {}).get("env") or {}
    return "openloop" if env.get("kind") == REAL_ROBOT else "rollout"


def _counts(summary: dict[str, float]) -> str:
    return ", ".join(f"{int(v)} {k.split('/')[1]}" for k, v in summary.items() if k.startswith("trials/"))
