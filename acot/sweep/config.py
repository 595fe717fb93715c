"""Typed configuration of a sweep: the search space, the objectives, the pruner, the study's storage.

Built by ``acot.configs.from_dict`` from the Hydra ``sweep`` node (``configs/sweep/<space>.yaml``, chosen with
``sweep=<space>``). Parameters are plain config paths (``model.iar.kv_downsample_ratio``) with an Optuna
distribution each; a trial applies its values as the overrides ``acot train`` would take on the command line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

Sampler = Literal["tpe", "random", "grid", "nsga2"]
PrunerKind = Literal[
    "none", "median", "percentile", "successive_halving", "hyperband", "patient", "threshold"
]
Direction = Literal["maximize", "minimize"]
Evaluate = Literal["auto", "rollout", "openloop", "none"]


@dataclass(frozen=True)
class ParamSpec:
    """One searched config path: ``choices`` (categorical), or ``low``/``high`` (int when both are ints and
    ``log`` is false or ``type: int``; float otherwise), optionally ``log`` / ``step``."""

    choices: tuple[Any, ...] | None = None
    low: float | None = None
    high: float | None = None
    log: bool = False
    step: float | None = None
    type: Literal["auto", "int", "float"] = "auto"

    def check(self, path: str) -> None:
        ranged = self.low is not None or self.high is not None
        if (self.choices is None) == (not ranged):
            raise ValueError(
                f"sweep.params.{path}: give either choices: [...] or low: / high: (a range), not "
                f"{'both' if ranged else 'neither'}"
            )
        if self.choices is not None:
            if len(self.choices) == 0:
                raise ValueError(f"sweep.params.{path}.choices is empty")
            return
        if self.low is None or self.high is None or not self.low < self.high:
            raise ValueError(f"sweep.params.{path}: a range needs low < high, got {self.low}..{self.high}")
        if self.log and (self.low <= 0 or self.step is not None):
            raise ValueError(f"sweep.params.{path}: log: true needs low > 0 and no step")
        if self.type not in ("auto", "int", "float"):
            raise ValueError(f"sweep.params.{path}.type={self.type!r}; use auto, int or float")

    @property
    def is_int(self) -> bool:
        if self.type != "auto":
            return self.type == "int"
        return all(isinstance(v, int) and not isinstance(v, bool) for v in (self.low, self.high)) and (
            self.step is None or float(self.step).is_integer()
        )


@dataclass(frozen=True)
class Objective:
    """A metric of the trial (``eval/success_rate``, ``eval/success_lower95``, ``eval/mse``,
    ``eval/policy_latency_ms/p50``, ``val/action_mse``, ``train/loss``; see docs/sweeps.md) and its direction."""

    metric: str = "eval/success_rate"
    direction: Direction = "maximize"

    def __post_init__(self):
        if self.direction not in ("maximize", "minimize"):
            raise ValueError(f"sweep.objectives: direction {self.direction!r}; use maximize or minimize")
        if "/" not in self.metric:
            raise ValueError(
                f"sweep.objectives: metric {self.metric!r} needs its group, e.g. eval/success_rate, "
                "val/action_mse or train/loss"
            )


@dataclass(frozen=True)
class PrunerConfig:
    """Stops a trial's training early on its validation metric, reported from rank 0 every ``train.eval_every``
    steps. Optuna compares intermediate values in the study's direction: a ``metric`` of the other direction
    (a loss under a success objective) is reported negated."""

    kind: PrunerKind = "none"
    metric: str = "val/action_mse"  # a key of the training's validation row (acot/train/validation.py)
    direction: Direction = "minimize"
    n_startup_trials: int = 2  # median / percentile: trials that run to the end before any is pruned
    n_warmup_steps: int = 0  # steps of a trial before it may be pruned
    interval_steps: int = 1
    percentile: float = 50.0
    min_resource: int | str = "auto"  # successive_halving / hyperband: in training steps
    max_resource: int | str = "auto"  # hyperband
    reduction_factor: int = 3
    patience: int = 2  # patient: wraps the median pruner; evaluations without improvement before it may prune
    min_delta: float = 0.0
    lower: float | None = None  # threshold: prune below / above these values (in the metric's own sign)
    upper: float | None = None

    def __post_init__(self):
        if self.kind not in PrunerKind.__args__:
            raise ValueError(f"sweep.pruner.kind={self.kind!r}; use one of {', '.join(PrunerKind.__args__)}")
        if self.direction not in ("maximize", "minimize"):
            raise ValueError(f"sweep.pruner.direction={self.direction!r}; use maximize or minimize")
        if not self.metric.startswith("val/"):
            raise ValueError(
                f"sweep.pruner.metric={self.metric!r}: pruning sees the training's validation row, e.g. "
                "val/action_mse or val/loss"
            )
        if self.kind == "threshold" and self.lower is None and self.upper is None:
            raise ValueError("sweep.pruner.kind=threshold needs sweep.pruner.lower or sweep.pruner.upper")
        if self.interval_steps < 1 or self.reduction_factor < 2 or self.patience < 0:
            raise ValueError("sweep.pruner: interval_steps >= 1, reduction_factor >= 2, patience >= 0")


@dataclass(frozen=True)
class SweepConfig:
    space: str = "custom"  # the configs/sweep/<space>.yaml chosen (set by the CLI)
    study: str | None = None  # None: "<benchmark>-<space>"
    # None: an Optuna journal file sweeps/<study>/study.journal (safe for several processes on one host);
    # an RDB URL (sqlite:////abs/path.db, postgresql://user@host/db) for a cluster, where a journal on NFS is not
    storage: str | None = None
    dir: str = "sweeps"  # root of the study directories (trials, report); shared storage on a cluster
    sampler: Sampler = "tpe"
    seed: int = 0
    n_trials: int | None = None  # trials the study should hold (None: every grid point; required otherwise)
    parallel: int = 1  # trials in flight at once (each also waits for its Ray resources)
    params: dict[str, ParamSpec] = field(default_factory=dict)
    points: tuple[dict[str, Any], ...] | None = None  # grid: the points to run, in order (None: the product)
    objectives: tuple[Objective, ...] = (Objective(),)
    pruner: PrunerConfig = field(default_factory=PrunerConfig)
    evaluate: Evaluate = "auto"  # auto: rollout on simulated benchmarks, openloop on real-robot datasets
    retries: int = 0  # further attempts of a trial that failed (an exception, a killed worker, a NaN loss)
    resume_interrupted: bool = True  # a trial of a stopped sweep runs again, resuming its checkpoints
    # the report pools complete trials over this parameter (an ablation's seeds): per-task and suite successes
    # per group of the other parameters, Wilson intervals, which overlap (acot/sweep/pooled.py)
    pool_over: str | None = None
    # a second home for the study's small records (journal, report, per-trial summaries), refreshed after every
    # trial: <archive>/<study>/, e.g. a directory in git (acot/sweep/archive.py); null: none
    archive: str | None = None

    def __post_init__(self):
        params = {}
        for path, spec in (self.params or {}).items():
            spec = spec if isinstance(spec, ParamSpec) else _param(path, spec)
            spec.check(path)
            params[path] = spec
        object.__setattr__(self, "params", params)
        objectives = tuple(o if isinstance(o, Objective) else _objective(o) for o in self.objectives)
        object.__setattr__(self, "objectives", objectives)
        if not params:
            raise ValueError("sweep.params is empty: name at least one config path to search")
        if self.sampler not in Sampler.__args__:
            raise ValueError(f"sweep.sampler={self.sampler!r}; use one of {', '.join(Sampler.__args__)}")
        if not objectives:
            raise ValueError("sweep.objectives is empty: name the metric to optimise")
        if len({o.metric for o in objectives}) != len(objectives):
            raise ValueError("sweep.objectives names a metric twice")
        if len(objectives) > 1 and self.pruner.kind != "none":
            raise ValueError(
                "sweep.pruner: Optuna cannot prune multi-objective studies; set sweep.pruner.kind=none"
            )
        if self.parallel < 1 or self.retries < 0:
            raise ValueError("sweep.parallel must be >= 1 and sweep.retries >= 0")
        if self.sampler == "grid":
            ranged = [p for p, s in params.items() if s.choices is None and not (s.is_int and s.step)]
            if ranged and self.points is None:
                raise ValueError(
                    f"sweep.sampler=grid needs a finite grid: sweep.params.{ranged[0]} is a continuous range; "
                    "give it choices: [...] (or an int range with a step), or list sweep.points"
                )
        elif self.points is not None:
            raise ValueError("sweep.points lists grid points: use it with sweep.sampler=grid")
        elif self.n_trials is None:
            raise ValueError(f"sweep.sampler={self.sampler} needs sweep.n_trials=<how many trials>")
        if self.n_trials is not None and self.n_trials < 0:
            raise ValueError(f"sweep.n_trials must be >= 0, got {self.n_trials}")
        if self.points is not None:
            points = tuple(dict(p) for p in self.points)
            for point in points:
                for path, value in point.items():
                    if path not in params:
                        raise ValueError(
                            f"sweep.points: {path!r} is not one of sweep.params ({', '.join(params)})"
                        )
                    if not contains(params[path], value):
                        raise ValueError(f"sweep.points: {path}={value!r} is outside sweep.params.{path}")
                missing = [p for p in params if p not in point]
                if missing:
                    raise ValueError(f"sweep.points: {point} has no value for {missing[0]}")
            object.__setattr__(self, "points", points)
        if self.pool_over is not None and self.pool_over not in params:
            raise ValueError(
                f"sweep.pool_over={self.pool_over!r} is not one of sweep.params ({', '.join(params)}): name the "
                "parameter whose trials are pooled (e.g. train.seed), or null"
            )

    def study_name(self, benchmark: str) -> str:
        return self.study or f"{benchmark}-{self.space}"

    @property
    def directions(self) -> list[str]:
        return [o.direction for o in self.objectives]

    @property
    def prune_sign(self) -> float:
        """+1 when the pruning metric improves in the study's (first objective's) direction, else -1."""
        return 1.0 if self.pruner.direction == self.objectives[0].direction else -1.0


def contains(spec: ParamSpec, value: Any) -> bool:
    if spec.choices is not None:
        return value in spec.choices
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return False
    return spec.low <= value <= spec.high


def _param(path: str, spec: Any) -> ParamSpec:
    from acot.configs import from_dict

    if isinstance(spec, list | tuple):  # shorthand: `model.variant: [baseline, ear]`
        spec = {"choices": spec}
    if not isinstance(spec, dict):
        raise ValueError(f"sweep.params.{path}: expected choices: [...] or low: / high:, got {spec!r}")
    return from_dict(ParamSpec, spec, f"sweep.params.{path}")


def _objective(spec: Any) -> Objective:
    from acot.configs import from_dict

    if isinstance(spec, str):  # shorthand: `eval/success_rate` (maximised) or `-val/action_mse` (minimised)
        return Objective(spec.lstrip("-+"), "minimize" if spec.startswith("-") else "maximize")
    return from_dict(Objective, dict(spec), "sweep.objectives")
