"""Open-loop evaluation on held-out LeRobot episodes, the real-robot protocol: `acot openloop policy=<dir>
benchmark=<b> dataset=<LeRobot root> output=<json> [openloop.stride=5 openloop.val_fraction=0.1
openloop.split_seed=0 openloop.episodes=[...]]`.

For a robot without a simulator (`benchmark=agibot_g1`) the policy is scored against demonstrations it did not
train on: per-dimension chunk MSE, error of the first action, gripper accuracy (acot/eval/openloop.py). The
held-out episodes are the training run's validation split, so `openloop.val_fraction` / `openloop.split_seed`
must equal the run's `train.data.val_fraction` / `train.seed` (the defaults follow them). The policy is
evaluated exactly as `acot serve` would serve it (`serve.inference`, `serve.safety`). Writes `output` and logs
one MLflow run.
"""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from acot.configs import from_dict, to_dict
from acot.eval.openloop import OpenLoopConfig, evaluate_openloop
from acot.eval.policy_runner import PolicyRunner
from acot.jsonio import write_json
from acot.train.config import TrainConfig
from pipelines.common import dataset_spec, plain, required_path
from pipelines.serve import policy_settings
from pipelines.tracking import parent_run, resolve_policy, run_tags, tracking_config

log = logging.getLogger(__name__)

SCALARS = ("mse", "chunk_start_l2", "gripper_accuracy")


def flat_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    """The scalars of an open-loop evaluation, as MLflow and a sweep's objectives name them."""
    flat = {k: metrics[k] for k in SCALARS if metrics[k] is not None}  # no gripper: accuracy is None
    flat.update({f"mse/{i}": v for i, v in enumerate(metrics["mse_per_dim"])})
    return flat


def _log_mlflow(
    cfg: DictConfig, output: Path, name: str, settings: dict, metrics: dict, training: tuple[str, str] | None
) -> None:
    """The evaluation's own run, and its scores onto the training run of the policy (eval/<b>/openloop/...)."""
    from mlflow import MlflowClient

    from acot.train import tracking as T
    from acot.train.registry import log_evaluation

    tracking = tracking_config(cfg)
    uri = tracking.tracking_uri
    tags = run_tags(cfg, "openloop")
    # Nothing to resume: every evaluation is an MLflow run of its own; the record beside the metrics file
    # names the run that wrote them.
    record_dir = output.with_name(output.stem + ".mlflow")
    (record_dir / T.RUN_FILE).unlink(missing_ok=True)
    run_id = T.start_run(
        uri, tracking.experiment, record_dir, name, settings, tags, parent_run(cfg, tracking, tags)
    )
    client = MlflowClient(uri)
    flat = flat_metrics(metrics)
    for key, value in flat.items():
        client.log_metric(run_id, key, float(value))
    if training is not None:
        client.set_tag(run_id, "training_run_id", training[1])
        prefix = f"eval/{metrics['benchmark']}/openloop"
        log_evaluation(training[0], training[1], prefix, flat, {f"{prefix}/mse": f"{metrics['mse']:.6g}"})
    T.finish_run(uri, run_id, [(None, output)])


def _training_config(cfg: DictConfig, policy_dir: Path) -> TrainConfig:
    """The train config of the run that wrote the policy (its effective config.yaml beside it), else the one
    composed here: only its held-out episodes are scored."""
    import yaml

    written = policy_dir.parent / "config.yaml"
    if written.is_file():
        return from_dict(TrainConfig, (yaml.safe_load(written.read_text()) or {}).get("train"), "train")
    return from_dict(TrainConfig, plain(cfg.train), "train")


def main(cfg: DictConfig) -> int:
    evaluate(cfg)
    return 0


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Score the policy on held-out episodes -> the metrics written to `output`."""
    spec = dataset_spec(cfg)
    openloop = from_dict(OpenLoopConfig, plain(cfg.openloop), "openloop")
    policy_dir, training = resolve_policy(cfg, example="runs/agibot_g1/policy")
    train = _training_config(cfg, policy_dir)  # null: the split the training run held out
    openloop = dataclasses.replace(
        openloop,
        val_fraction=train.data.val_fraction if openloop.val_fraction is None else openloop.val_fraction,
        split_seed=train.seed if openloop.split_seed is None else openloop.split_seed,
    )
    dataset = required_path(cfg, "dataset", exists=True, example="data/lerobot/agibot_g1").resolve()
    output = required_path(cfg, "output", example="metrics/openloop.json")

    inference, safety = policy_settings(cfg)
    runner = PolicyRunner.from_dir(policy_dir, spec, inference, safety)
    log.info("open loop: policy %s on %s (%s), stride %d", policy_dir, dataset, spec.name, openloop.stride)
    scores = evaluate_openloop(runner, dataset, spec, openloop)
    metrics: dict[str, Any] = {"benchmark": spec.name, "policy": str(policy_dir), **scores}
    write_json(output, metrics)

    settings = {
        "benchmark": spec.name,
        "policy": str(policy_dir),
        "dataset": str(dataset),
        "openloop": to_dict(openloop),
        "inference": {k: v for k, v in to_dict(inference).items() if k != "device"},
    }
    _log_mlflow(cfg, output, f"openloop-{spec.name}", settings, metrics, training)
    grip = metrics["gripper_accuracy"]
    log.info(
        "open loop on %d episodes, %d frames: mse %.4g, first-action l2 %.4g, gripper accuracy %s",
        len(metrics["episodes"]),
        metrics["frames"],
        metrics["mse"],
        metrics["chunk_start_l2"],
        "n/a" if grip is None else f"{grip:.1%}",
    )
    return metrics
