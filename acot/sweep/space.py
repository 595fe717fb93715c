"""The search space as Optuna distributions, and the grid's points."""

from __future__ import annotations

import itertools
import json
from typing import Any

import optuna

from acot.sweep.config import SweepConfig


def _storable(value: Any) -> Any:
    """Optuna's categorical choices are None / bool / int / float / str: a list value (``[8, 8]``) is kept as
    its JSON text and turned back by ``decode``."""
    return json.dumps(list(value)) if isinstance(value, list | tuple) else value


def decode(value: Any) -> Any:
    if isinstance(value, str) and value.startswith("[") and value.endswith("]"):
        try:
            return json.loads(value)
        except json.JSONDecodeError:
            return value
    return value


def suggest(trial: optuna.Trial, cfg: SweepConfig) -> dict[str, Any]:
    """The trial's value of every searched path (an enqueued trial gets its queued values)."""
    out = {}
    for path, spec in cfg.params.items():
        if spec.choices is not None:
            value = trial.suggest_categorical(path, [_storable(c) for c in spec.choices])
        elif spec.is_int:
            step = int(spec.step) if spec.step else 1
            value = trial.suggest_int(path, int(spec.low), int(spec.high), step=step, log=spec.log)
        else:
            value = trial.suggest_float(path, float(spec.low), float(spec.high), step=spec.step, log=spec.log)
        out[path] = decode(value)
    return out


def grid_points(cfg: SweepConfig) -> list[dict[str, Any]]:
    """``sweep.points`` as given, else the product of every parameter's values, first parameter slowest."""
    if cfg.points is not None:
        return [dict(p) for p in cfg.points]
    values = []
    for spec in cfg.params.values():
        if spec.choices is not None:
            values.append(list(spec.choices))
        else:
            step = int(spec.step or 1)
            values.append(list(range(int(spec.low), int(spec.high) + 1, step)))
    return [dict(zip(cfg.params, combo)) for combo in itertools.product(*values)]


def storable_params(point: dict[str, Any]) -> dict[str, Any]:
    """A point in the form Optuna stores it (for ``enqueue_trial`` and comparing with stored trials)."""
    return {k: _storable(v) for k, v in point.items()}


def label(params: dict[str, Any]) -> str:
    return ", ".join(f"{k}={decode(v)}" for k, v in params.items())
