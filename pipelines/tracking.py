"""MLflow for the stages: the tracking config resolved, the tags every run carries, the pipeline's parent run,
and policies named by the model registry (``policy=models:/<name>/<version>``)."""

from __future__ import annotations

import hashlib
import os
import subprocess
from dataclasses import replace
from pathlib import Path

from omegaconf import DictConfig

from acot.configs import from_dict
from pipelines.common import PROJECT_ROOT, plain, required_path


def tracking_config(cfg: DictConfig):
    """The `mlflow` section resolved: the URI is the config's, else MLflow's own MLFLOW_TRACKING_URI, else one
    absolute sqlite database for the whole project (stages run from different working directories); the
    experiment the config's, else one per benchmark, ``acot/<benchmark>``."""
    from acot.train.config import TrackingConfig

    tracking = from_dict(TrackingConfig, plain(cfg.get("mlflow")), "mlflow")
    uri = (
        tracking.tracking_uri
        or os.environ.get("MLFLOW_TRACKING_URI")
        or f"sqlite:///{PROJECT_ROOT / 'mlflow.db'}"
    )
    return replace(tracking, tracking_uri=uri, experiment=tracking.experiment or f"acot/{cfg.benchmark.name}")


def git_version() -> tuple[str, bool]:
    """(commit, whether tracked files have changes) of the project the command runs in: the working directory
    (DVC runs stages in the project root of its checkout or experiment copy), else the code's own checkout;
    ("unknown", False) outside git."""

    def git(root: Path, *args: str) -> str:
        out = subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() if out.returncode == 0 else ""

    try:
        for root in (Path.cwd(), PROJECT_ROOT):
            commit = git(root, "rev-parse", "HEAD")
            if commit:
                # what DVC writes during a run (dvc.lock, metrics) does not count as a change of the code
                status = git(root, "status", "--porcelain", "--untracked-files=no", "--", ".", *_DVC_WRITES)
                return commit, bool(status)
    except OSError:
        pass
    return "unknown", False


_DVC_WRITES = (":(exclude)dvc.lock", ":(exclude)metrics")


def run_tags(cfg: DictConfig, stage: str, model=None) -> dict[str, str]:
    """What every MLflow run is tagged with, so runs filter and group by them in the UI and `acot runs`."""
    commit, dirty = git_version()
    tags = {
        "stage": stage,
        "benchmark": str(cfg.benchmark.name),
        "recipe": str(cfg.get("recipe")),
        "model_preset": str(cfg.model.get("preset")),
        "git_commit": commit,
        "git_dirty": str(dirty).lower(),
    }
    if model is not None:
        tags["variant"] = model.variant
        tags["conditioning"] = model.conditioning.kind
    if os.environ.get("DVC_EXP_NAME"):  # set by `dvc exp run` for its stages
        tags["dvc_experiment"] = os.environ["DVC_EXP_NAME"]
    return tags


def parent_run(cfg: DictConfig, tracking, tags: dict[str, str]) -> str | None:
    """The run to nest this stage's run under: `mlflow.parent` as a run id, or for "dvc" the pipeline run of
    this benchmark, code version, params.yaml and DVC experiment (created by its first stage)."""
    from acot.train import tracking as T

    if tracking.parent in (None, ""):
        return None
    if tracking.parent != "dvc":
        return tracking.parent
    params = Path.cwd() / "params.yaml"  # DVC runs every stage in the project root of its (experiment) copy
    key = hashlib.sha256(
        "\n".join(
            [
                tags["benchmark"],
                tags["git_commit"],
                tags["git_dirty"],
                tags.get("dvc_experiment", ""),
                params.read_text() if params.is_file() else "",
            ]
        ).encode()
    ).hexdigest()[:16]
    name = f"pipeline {tags['benchmark']} {tags.get('dvc_experiment') or tags['git_commit'][:8]}"
    keep = ("benchmark", "recipe", "git_commit", "git_dirty", "dvc_experiment")
    return T.pipeline_run(
        tracking.tracking_uri, tracking.experiment, key, name, {k: v for k, v in tags.items() if k in keep}
    )


def resolve_policy(cfg: DictConfig, example: str = "runs/sim/policy") -> tuple[Path, tuple[str, str] | None]:
    """`policy=` as a local directory, and (tracking URI, run id) of the training run that produced it (None
    where unknown). A path, or a registered model (`models:/<name>/<version>`, `models:/<name>@<alias>`)
    downloaded once into $ACOT_MODEL_CACHE (default ~/.cache/acot/models)."""
    from acot.train.registry import fetch_policy, training_run_of

    value = str(cfg.get("policy") or "")
    if not value.startswith("models:/"):
        policy_dir = required_path(cfg, "policy", exists=True, example=example).resolve()
        return policy_dir, training_run_of(policy_dir)
    uri = tracking_config(cfg).tracking_uri
    cache = Path(os.environ.get("ACOT_MODEL_CACHE", Path.home() / ".cache" / "acot" / "models"))
    policy_dir, run_id = fetch_policy(uri, value, cache)
    return policy_dir, (uri, run_id)
