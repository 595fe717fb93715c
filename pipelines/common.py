"""Shared plumbing of the stage entry points: typed configs out of the composed Hydra config, paths, JSON."""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from acot.configs import from_dict
from acot.data.spec import DatasetSpec
from pipelines.gate import placeholder_reason
from pipelines.schema import strip_unset

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def plain(node: Any) -> Any:
    """A resolved, plain-Python copy of a config node, without the leaves nothing has set (pipelines/schema.py):
    building the typed config from it applies the dataclass's defaults (or the preset's) to those."""
    if not isinstance(node, DictConfig):
        return node
    return strip_unset(OmegaConf.to_container(node, resolve=True, throw_on_missing=False))


def dataset_spec(cfg: DictConfig) -> DatasetSpec:
    """The benchmark's DatasetSpec: its `spec` section over the dataclass defaults."""
    return from_dict(
        DatasetSpec,
        {"name": cfg.benchmark.name, **(plain(cfg.benchmark.get("spec")) or {})},
        "benchmark.spec",
    )


def required_path(cfg: DictConfig, key: str, *, exists: bool = False, example: str = "<path>") -> Path:
    value = cfg.get(key)
    if value in (None, ""):
        raise ValueError(f"missing `{key}=`; pass it on the command line, e.g. {key}={example}")
    path = Path(str(value)).expanduser()
    if exists and not path.exists():
        raise ValueError(f"{key}={path} does not exist")
    if exists:
        reason = placeholder_reason(path)  # a skipped DVC stage's output (pipelines/gate.py)
        if reason:
            raise ValueError(f"{key}={path} is the placeholder of a skipped DVC stage, not a result: {reason}")
    return path


def model_config(cfg: DictConfig, spec: DatasetSpec, state_dim: int | None):
    """The model config: the recipe's preset and method options (and the command line's `model.*`), with its
    data-facing fields taken from the benchmark, the single source of truth.

    Presets describe network sizes; action dim (at least the benchmark's: more pads with zero dims, as the
    official recipe pads to 32), horizons (H, H_ref), the state input, the cameras and the
    width of the environment state the conditioning trains on come from the benchmark's DatasetSpec (the
    state width from its statistics; None before they exist: the preset's then). An explicit `model.<field>=`
    that disagrees with the benchmark is an error rather than a silent mismatch between data and model, and
    so is a recipe whose conditioning needs a feature the benchmark does not record.
    """
    from acot.model.config import model_config_from_dict

    node = plain(cfg.model) or {}
    derived: dict[str, Any] = {
        "action_dim": spec.action_space.dim,
        "action_horizon": spec.chunk.action_horizon,
        "ref_horizon": spec.chunk.ref_horizon,
    }
    if spec.use_state and state_dim is not None:
        derived["state_dim"] = state_dim
    conditioning = dict(node.get("conditioning") or {})
    if conditioning.get("kind", "none") != "none":
        if not spec.features.env_state_keys:
            recipe = cfg.get("recipe", None)
            raise ValueError(
                f"recipe {recipe} conditions on observation.environment_state (model.conditioning.kind="
                f"{conditioning['kind']}), which benchmark {spec.name} does not record "
                f"(spec.features.env_state_keys); use recipe={spec.name} or recipe=sim_plain, or set "
                "model.conditioning.kind=none"
            )
        derived["conditioning"] = {**conditioning, "env_state_dim": spec.features.env_state_dim}
    if node.get("action_dim", derived["action_dim"]) > derived["action_dim"]:
        derived["action_dim"] = node["action_dim"]  # padded with zero dims, as the official recipe's 32
    clash = {
        k: (node[k], v) for k, v in derived.items() if k in node and node[k] != v and k != "conditioning"
    }
    if "env_state_dim" in conditioning and conditioning["env_state_dim"] != spec.features.env_state_dim:
        clash["conditioning.env_state_dim"] = (conditioning["env_state_dim"], spec.features.env_state_dim)
    if clash:
        k, (ours, theirs) = next(iter(clash.items()))
        raise ValueError(f"model.{k}={ours} contradicts benchmark {spec.name} ({theirs}); drop the override")
    state_mode = node.get("state_mode", "continuous" if spec.use_state else "none")
    image_keys = node.get("image_keys", list(spec.features.image_features))
    return model_config_from_dict({**node, **derived, "state_mode": state_mode, "image_keys": image_keys})


def weights_digest(policy_dir: Path) -> str:
    """sha256 of the policy's config, statistics and weights: a resumed log must belong to the same policy
    (`acot rollout` keys its log with it; `acot serve` publishes it in its metadata frame)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in Path(policy_dir).iterdir() if p.is_file()):
        digest.update(path.name.encode())
        with path.open("rb") as f:
            while block := f.read(2**24):
                digest.update(block)
    return digest.hexdigest()


@contextmanager
def log_to_file(path: Path, *names: str) -> Iterator[None]:
    """While inside, the records of the named loggers (the root's when none is named) also go to ``path``,
    appended, at INFO and above even where nothing configured logging (a Ray worker)."""
    handler = logging.FileHandler(path)
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    loggers = [logging.getLogger(name) for name in names] or [logging.getLogger()]
    for logger in loggers:
        if logger.getEffectiveLevel() > logging.INFO:
            logger.setLevel(logging.INFO)
        logger.addHandler(handler)
    try:
        yield
    finally:
        for logger in loggers:
            logger.removeHandler(handler)
        handler.close()
