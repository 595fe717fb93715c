"""The schema of the Hydra tree: every field of the typed configs under its plain path.

The typed configs are frozen dataclasses in ``acot/`` (ModelConfig, TrainConfig, DatasetSpec, ...); their
defaults live there, and the model's also in its preset (acot/model/presets.py). This module mirrors them as
structured configs and registers the root in Hydra's ConfigStore as ``schema``, the first entry of
``configs/config.yaml``'s defaults, so that

- every field exists in the composed config: ``model.iar.kv_downsample_ratio=4`` or ``train.optim.lr=3e-4``
  override it on the command line without Hydra's ``+``, and a sweep names fields the same way;
- a key that is not a field is still an error (``pipelines.cli`` adds the "did you mean" hint);
- the yaml files hold values only, never a copy of a default.

Leaves are untyped and unset (``???``) until a yaml file or the command line sets them; ``plain`` drops the
unset ones, so the typed config's own default (or the preset's) applies where the dataclass is built. The
values are validated there too (``__post_init__``), with messages that say how to fix them.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from typing import Any

from omegaconf import MISSING

from acot.data.spec import DatasetSpec
from acot.model.config import ModelConfig
from acot.train.config import RayConfig, TrackingConfig, TrainConfig

UNSET = MISSING  # "???": the value of a leaf nothing has set


@functools.cache
def mirror(cls: type, exclude: tuple[str, ...] = (), extra: tuple[str, ...] = ()) -> type:
    """A structured-config twin of dataclass ``cls``: nested dataclass fields become nested sections, every
    other field (and each name in ``extra``) an untyped leaf defaulting to ``???``; values are checked by
    ``cls`` itself, not by Hydra. Fields in ``exclude`` are left out."""
    hints = typing.get_type_hints(cls)
    fields: list[tuple[str, Any, dataclasses.Field]] = [
        (name, Any, dataclasses.field(default=UNSET)) for name in extra
    ]
    for f in dataclasses.fields(cls):
        if not f.init or f.name in exclude:
            continue
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            section = mirror(tp)
            fields.append((f.name, section, dataclasses.field(default_factory=section)))
        else:
            fields.append((f.name, Any, dataclasses.field(default=UNSET)))
    return dataclasses.make_dataclass(f"{cls.__name__}Schema", fields)


def _section(schema: type) -> dataclasses.Field:
    return dataclasses.field(default_factory=schema)


def _leaf(default: Any = UNSET) -> dataclasses.Field:
    return dataclasses.field(default=default)


@dataclasses.dataclass
class BenchmarkSchema:
    """configs/benchmark/<name>.yaml: what the data and the environment are."""

    name: Any = UNSET
    spec: Any = _section(mirror(DatasetSpec, exclude=("name",)))  # the name is the benchmark's
    sim: Any = _leaf(None)  # the embedded simulator's section (tasks, render profile); None elsewhere


@dataclasses.dataclass
class RootSchema:
    """configs/config.yaml and its groups. Sections without a dataclass of their own (collect, rollout,
    serve, ...) list every key with its value in their yaml, so they take plain paths as they are."""

    benchmark: Any = _section(BenchmarkSchema)
    # `preset` names the shape (acot/model/presets.py) the other fields override
    model: Any = _section(mirror(ModelConfig, extra=("preset",)))
    train: Any = _section(mirror(TrainConfig))
    ray: Any = _section(mirror(RayConfig))
    mlflow: Any = _section(mirror(TrackingConfig))
    recipe: Any = _leaf()  # the recipe group's choice, filled in by pipelines.cli.compose
    collect: Any = _leaf()
    convert: Any = _leaf()
    validate: Any = _leaf()
    check: Any = _leaf()
    stats: Any = _leaf()
    openloop: Any = _leaf()
    rollout: Any = _leaf()
    serve: Any = _leaf()
    input: Any = _leaf(None)
    output: Any = _leaf(None)
    dataset: Any = _leaf(None)
    report: Any = _leaf(None)
    policy: Any = _leaf(None)
    repo_id: Any = _leaf(None)
    runs: Any = _leaf()
    sweep: Any = _leaf(
        None
    )  # configs/sweep/<space>.yaml when `sweep=<space>` (acot sweep); schema: SweepConfig
    reporting: Any = _leaf()
    filter: Any = _leaf(None)  # acot runs: an MLflow search filter
    sort: Any = _leaf(None)  # acot runs: an MLflow order_by clause


def register() -> None:
    """Store the schema as ``schema`` (idempotent: the ConfigStore keeps the last node of a name)."""
    from hydra.core.config_store import ConfigStore

    from acot.sweep.config import SweepConfig

    store = ConfigStore.instance()
    store.store(name="schema", node=RootSchema)
    # every configs/sweep/<space>.yaml starts from this (`defaults: [schema, _self_]`): each SweepConfig field
    # takes its plain path, `sweep.n_trials=20`
    store.store(group="sweep", name="schema", node=mirror(SweepConfig))


def strip_unset(value: Any) -> Any:
    """A plain container without the leaves nothing has set."""
    if isinstance(value, dict):
        out = {}
        for key, item in value.items():
            item = strip_unset(item)
            if item is not _DROP:
                out[key] = item
        return out
    if value == UNSET:
        return _DROP
    return value


_DROP = object()
