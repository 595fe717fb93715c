"""Pruning from inside a training run: rank 0 of the trial's Ray Train worker group reports each validation
value to the study and asks its pruner; the training loop broadcasts the answer and every rank stops cleanly.

The hook is plain data (Ray pickles it to the workers) and opens the study's storage where it runs: a journal
file every process on the host can lock, or an RDB the cluster's nodes reach.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Any

from acot.sweep.config import PrunerConfig

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OptunaPruning:
    """``acot.train.loop.PruningHook`` for one Optuna trial."""

    storage: str  # acot.sweep.study.storage_url
    study: str
    trial_id: int
    pruner: PrunerConfig
    sign: float = 1.0  # -1: the metric improves against the study's direction, so it is reported negated

    @property
    def metric(self) -> str:
        return self.pruner.metric

    def __call__(self, step: int, metrics: dict[str, Any]) -> bool:
        import optuna

        from acot.sweep.study import build_pruner, open_storage

        if self.metric not in metrics:
            raise ValueError(
                f"sweep.pruner.metric={self.metric} is not in the validation row "
                f"({', '.join(sorted(k for k in metrics if k.startswith('val/')))})"
            )
        value = float(metrics[self.metric])
        if not math.isfinite(value):
            return True  # nothing to gain from training a diverged trial further
        study = optuna.load_study(
            study_name=self.study,
            storage=open_storage(self.storage),
            pruner=build_pruner(self.pruner),
            sampler=optuna.samplers.RandomSampler(),  # never samples: the trial's params are already set
        )
        trial = optuna.trial.Trial(study, self.trial_id)
        trial.report(self.sign * value, step)
        prune = trial.should_prune()
        if prune:
            log.info("pruned at step %d: %s = %.5g", step, self.metric, value)
        return prune
