"""Shared plumbing of the stage entry points: typed configs out of the composed Hydra config, paths, JSON."""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from acot.configs import from_dict
from acot.data.spec import DatasetSpec

PROJECT_ROOT = Path(__file__).resolve().parents[1]


def plain(node: Any) -> Any:
    """A resolved, plain-Python copy of a config node."""
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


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
    return path


def model_config(cfg: DictConfig, spec: DatasetSpec, state_dim: int | None):
    """The model config with its data-facing fields taken from the benchmark, the single source of truth.

    Presets describe network sizes; action dim, horizons (H, H_ref) and the state input come from the
    benchmark's DatasetSpec (and the state width from its statistics). An explicit `model.<field>=` override
    that disagrees with the benchmark is an error rather than a silent mismatch between data and model.
    A benchmark's own `model:` section (e.g. `sim`'s environment-state target) sits under the preset's and the
    command line's `model.*` values, so `+model.aux.kind=none` still turns it off (a different `aux.kind` from
    the command line drops the benchmark's whole `aux` section).
    The cameras default to the benchmark's inputs (a third camera is not silently dropped; first-frame inputs
    included); `model.image_keys=` may still pick a subset.
    """
    from acot.model.config import model_config_from_dict

    bench, line = plain(cfg.benchmark.get("model")) or {}, plain(cfg.model) or {}
    line_kind = (line.get("aux") or {}).get("kind")
    if line_kind is not None and line_kind != (bench.get("aux") or {}).get("kind"):
        # the benchmark's aux settings belong to its kind (sim's feed_source / feed_noise to env_state_guide):
        # another kind from the command line starts from that kind's defaults
        bench = {k: v for k, v in bench.items() if k != "aux"}
    line_vision = line.get("vision") or {}
    if line_vision.get("keypoints") == 0 and "keypoint_feed" not in line_vision:
        # likewise the benchmark's keypoint feed belongs to its keypoints: `+model.vision.keypoints=0` drops it
        bench = {
            **bench,
            "vision": {k: v for k, v in (bench.get("vision") or {}).items() if k != "keypoint_feed"},
        }
    node = plain(OmegaConf.merge(bench, line))
    derived = {
        "action_dim": spec.action_space.dim,
        "action_horizon": spec.chunk.action_horizon,
        "ref_horizon": spec.chunk.ref_horizon,
    }
    if spec.use_state:
        if not state_dim:
            raise ValueError(
                f"benchmark {spec.name} feeds state (spec.use_state) but the statistics have none"
            )
        derived["state_dim"] = state_dim
    clash = {k: (node[k], v) for k, v in derived.items() if k in node and node[k] != v}
    if clash:
        k, (ours, theirs) = next(iter(clash.items()))
        raise ValueError(f"model.{k}={ours} contradicts benchmark {spec.name} ({theirs}); drop the override")
    aux = dict(node.get("aux") or {})
    if aux.get("kind", "none") != "none":  # the auxiliary target's width is the dataset's, like the state's
        if not spec.features.env_state_keys:
            raise ValueError(
                f"model.aux.kind={aux['kind']} needs observation.environment_state, which benchmark {spec.name} "
                "does not declare (spec.features.env_state_keys); set model.aux.kind=none"
            )
        if aux.setdefault("dim", spec.features.env_state_dim) != spec.features.env_state_dim:
            raise ValueError(
                f"model.aux.dim={aux['dim']} contradicts benchmark {spec.name} "
                f"(env_state_dim {spec.features.env_state_dim}); drop the override"
            )
        node["aux"] = aux
    state_mode = node.get("state_mode", "continuous" if spec.use_state else "none")
    image_keys = node.get("image_keys", list(spec.features.input_image_features))
    return model_config_from_dict({**node, **derived, "state_mode": state_mode, "image_keys": image_keys})


def tracking_config(cfg: DictConfig):
    """The `mlflow` section with its URI resolved: the config's, else MLflow's own MLFLOW_TRACKING_URI, else one
    absolute sqlite database for the whole project (stages run from different working directories)."""
    import os

    from acot.train.config import TrackingConfig

    tracking = from_dict(TrackingConfig, plain(cfg.get("mlflow")), "mlflow")
    if tracking.tracking_uri is not None:
        return tracking
    uri = os.environ.get("MLFLOW_TRACKING_URI") or f"sqlite:///{PROJECT_ROOT / 'mlflow.db'}"
    return TrackingConfig(uri, tracking.experiment)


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
