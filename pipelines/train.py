"""Train a policy on Ray: `acot train dataset=<lerobot root> stats=<json> output=<run dir> model=<preset>
train.steps=N [train.fail_at_step=K] [ray.num_workers=W]`.

Writes `<output>/policy/` (EMA weights + config + norm stats: what `rollout` and `serve` load),
`<output>/metrics.json` (final step, final losses, samples/s, resumes, wall time, the pi0.5 mapping report
when `model.init` is set; also copied to `report=` when given) and `<output>/loss_curves.png`, and records one
MLflow run (params = the effective config, metrics per log interval, artifacts: config, loss curves, policy).
Running the same command again with the same output directory resumes from its latest checkpoint and continues
the same MLflow run.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from acot.configs import from_dict
from acot.data import lerobot_files
from acot.data.stats import load_stats
from acot.jsonio import write_json
from acot.train.config import RayConfig, TrackingConfig, TrainConfig
from acot.train.data import EXTRA_FEATURES, check_extras
from acot.train.loop import INIT_REPORT, TrainJob, check_init
from acot.train.resume import clear_stale_run
from pipelines.common import dataset_spec, model_config, plain, required_path, weights_digest
from pipelines.tracking import parent_run, run_tags, tracking_config

log = logging.getLogger(__name__)


def _init_summary(run_dir: Path) -> dict | None:
    """What metrics.json keeps of the pi0.5 mapping report: the checkpoint, the counts and every fault (the
    full lists, loaded and new parameters included, are in <run>/init_report.json and MLflow)."""
    path = run_dir / INIT_REPORT
    if not path.is_file():
        return None
    report = json.loads(path.read_text())
    keep = ("checkpoint", "counts", "missing", "unexpected", "mismatched")
    return {k: report[k] for k in keep}


def effective_config(cfg: DictConfig, job: TrainJob) -> dict:
    """The composed config with every typed section at the values the run uses (defaults and the preset
    filled in), so the run's config.yaml and MLflow params name each value, not `???`."""
    from acot.configs import to_dict
    from acot.model.config import model_config_to_dict

    out = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False)
    out["model"] = {"preset": cfg.model.get("preset"), **model_config_to_dict(job.model)}
    out["train"] = to_dict(job.train)
    out["benchmark"]["spec"] = {k: v for k, v in to_dict(job.spec).items() if k != "name"}
    out["ray"] = to_dict(from_dict(RayConfig, plain(cfg.ray), "ray"))
    out["mlflow"] = to_dict(tracking_config(cfg))
    return out


def build_job(cfg: DictConfig) -> tuple[TrainJob, RayConfig, TrackingConfig]:
    """Typed configs from the composed Hydra config (every user error surfaces here, before Ray starts)."""
    spec = dataset_spec(cfg)
    dataset = required_path(cfg, "dataset", exists=True, example="data/lerobot/sim").resolve()
    stats = required_path(cfg, "stats", exists=True, example="data/stats/sim.json")
    output = required_path(cfg, "output", example="runs/sim").resolve()
    loaded = load_stats(stats)
    state_stats = loaded.get("state")
    if spec.use_state and state_stats is None:
        raise ValueError(f"benchmark {spec.name} feeds state (spec.use_state) but {stats} has none")
    model = model_config(cfg, spec, None if state_stats is None else len(state_stats["mean"]))
    if model.init is not None:
        model = dataclasses.replace(model, init=str(Path(model.init).expanduser().resolve()))
    check_init(model)  # before Ray: a missing file or a checkpoint that does not fit fails here
    train = from_dict(TrainConfig, plain(cfg.train), "train")
    ray_cfg = from_dict(RayConfig, plain(cfg.ray), "ray")
    train.batch_layout(ray_cfg.num_workers)  # the global batch must split over the workers
    tracking = tracking_config(cfg)
    if spec.use_state and model.state_mode == "none":
        log.warning(
            "benchmark %s provides state but model.state_mode=none: the policy will ignore it", spec.name
        )
    features = lerobot_files.load_info(dataset).get("features", {})  # fail here, not in the Ray workers
    widths = {e: int(features[f]["shape"][0]) for e, f in EXTRA_FEATURES.items() if f in features}
    check_extras(model, dataset, widths, set(loaded))
    norm_stats = {k: {n: v.tolist() for n, v in e.items()} for k, e in loaded.items()}
    job = TrainJob(train, model, spec, dataset, norm_stats, output, ray_cfg.parallel, tracking.tracking_uri)
    return job, ray_cfg, tracking


def main(cfg: DictConfig) -> None:
    run(cfg)


def run(cfg: DictConfig, pruning=None) -> dict:
    """Train (resuming where the run directory has checkpoints) -> the run's metrics.json content. With a
    ``pruning`` hook (acot.train.loop.PruningHook, e.g. a sweep trial's pruner) the run may stop early: then
    ``pruned_at_step`` is set, nothing is exported or registered and the MLflow run ends KILLED."""
    from acot.model.policy import ACoTPolicy
    from acot.model.weights import save_policy
    from acot.train import tracking as T
    from acot.train.checkpoint import export_weights, latest_checkpoint
    from acot.train.ray_trainer import run_ray_training

    job, ray_cfg, tracking = build_job(cfg)
    run_dir = Path(job.run_dir)
    clear_stale_run(job)  # train.checkpoint.on_mismatch=restart: another config's checkpoints go first
    run_dir.mkdir(parents=True, exist_ok=True)
    resolved = effective_config(cfg, job)
    (run_dir / "config.yaml").write_text(OmegaConf.to_yaml(resolved))
    tags = run_tags(cfg, "train", job.model)
    run_id = T.start_run(
        tracking.tracking_uri,
        tracking.experiment,
        run_dir,
        ray_cfg.run_name or run_dir.name,
        resolved,
        tags,
        parent_run(cfg, tracking, tags),
    )
    job = TrainJob(**{**job.__dict__, "mlflow_run_id": run_id, "pruning": pruning})
    start = time.perf_counter()
    monitor = None
    if tracking.system_metrics is not None:
        monitor = T.system_metrics(tracking.tracking_uri, run_id, tracking.system_metrics)
    try:
        result = run_ray_training(job, ray_cfg)
    except BaseException:
        T.finish_run(tracking.tracking_uri, run_id, status="FAILED")
        raise
    finally:
        if monitor is not None:
            monitor.finish()
    wall = time.perf_counter() - start
    if result.get("pruned_at_step") is not None:
        return _pruned(cfg, run_dir, result, wall, run_id, tracking)

    # Export from the final checkpoint (full, unsharded weights), whatever parallelism trained it.
    checkpoint = latest_checkpoint(run_dir / "checkpoints")
    policy = ACoTPolicy(job.model)
    policy.load_state_dict(export_weights(checkpoint))
    save_policy(run_dir / "policy", policy, job.model, json.loads(required_path(cfg, "stats").read_text()))
    curves = T.plot_loss_curves(run_dir, run_dir / "loss_curves.png")
    metrics = {
        "final_step": result["step"],
        "loss": result.get("loss"),
        "action_flow": result.get("action_flow"),
        "ear_flow": result.get("ear_flow"),
        "aux": result.get("aux") if job.model.conditioning.extras else None,
        "samples_per_s": result.get("samples_per_s"),
        "resumes": result["resumes"],
        "train_seconds": result["train_seconds"],
        "wall_seconds": wall,
        "num_workers": ray_cfg.num_workers,
        "mlflow_run_id": run_id,
        "init": _init_summary(run_dir),  # the pi0.5 mapping report (model.init), else None
        "pruned_at_step": None,
    }
    write_json(run_dir / "metrics.json", metrics)
    if cfg.get("report"):
        write_json(Path(cfg.report), metrics)
    T.finish_run(
        tracking.tracking_uri,
        run_id,
        [
            (None, run_dir / "config.yaml"),
            (None, curves),
            (None, run_dir / "metrics.json"),
            *([(None, run_dir / INIT_REPORT)] if (run_dir / INIT_REPORT).is_file() else []),
            ("policy", run_dir / "policy"),
        ],
    )
    if tracking.registry:
        from acot.train.registry import model_name, register_policy

        name = model_name(job.spec.name)
        version = register_policy(
            tracking.tracking_uri, name, run_id, {"sha256": weights_digest(run_dir / "policy"), **tags}
        )
        log.info("registered the policy as models:/%s/%s", name, version)
    log.info(
        "trained %d steps in %.0fs (%d resumes) -> %s",
        result["step"],
        wall,
        result["resumes"],
        run_dir / "policy",
    )
    return metrics


def _pruned(cfg: DictConfig, run_dir: Path, result: dict, wall: float, run_id: str, tracking) -> dict:
    """A run its pruning hook stopped: its metrics (no policy is exported) and a KILLED MLflow run."""
    from acot.train import tracking as T

    metrics = {
        "final_step": result["step"],
        "pruned_at_step": result["pruned_at_step"],
        **{k: result.get(k) for k in ("loss", "action_flow", "ear_flow", "samples_per_s")},
        "resumes": result["resumes"],
        "train_seconds": result["train_seconds"],
        "wall_seconds": wall,
        "mlflow_run_id": run_id,
    }
    write_json(run_dir / "metrics.json", metrics)
    if cfg.get("report"):
        write_json(Path(cfg.report), metrics)
    T.finish_run(tracking.tracking_uri, run_id, [(None, run_dir / "metrics.json")], status="KILLED")
    log.info("pruned at step %d after %.0fs", result["step"], wall)
    return metrics
