"""Closed-loop evaluation on Ray env workers, resumable: `acot rollout policy=<dir> benchmark=<b>
output=<json> rollout.episodes=N rollout.workers=K [rollout.method=expert|random] [rollout=libero_plus]`.

Writes `output` (metrics: success rate + Wilson 95% interval, per task, lengths, budgets, latency) and, under
`rollout.dir`, `episodes-<digest>.jsonl` (the resume log, one per distinct evaluation: the same command
again continues where it stopped),
`videos/<task>/<trial>.mp4` and `success.png`; all of it is logged to one MLflow run. The policy is evaluated
exactly as `acot serve` would serve it (`serve.inference`, `serve.safety`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from acot.configs import from_dict, to_dict
from acot.eval.metrics import summarize
from acot.eval.policy_runner import PolicySource
from acot.eval.results import ResultLog
from acot.eval.rollout import RolloutConfig, run_rollouts
from acot.eval.suites import build_suite
from acot.jsonio import write_json
from pipelines.common import dataset_spec, plain, required_path, weights_digest
from pipelines.serve import policy_settings
from pipelines.tracking import parent_run, resolve_policy, run_tags, tracking_config

log = logging.getLogger(__name__)

# rollout.env.kind of a benchmark without a simulator (configs/rollout/agibot_g1.yaml): evaluated open loop.
REAL_ROBOT = "real_robot"


def success_chart(metrics: dict[str, Any], title: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(metrics["per_task"])
    rates = [metrics["per_task"][t]["success_rate"] for t in tasks]
    lo = [max(0.0, r - metrics["per_task"][t]["success_ci95"][0]) for t, r in zip(tasks, rates)]
    hi = [max(0.0, metrics["per_task"][t]["success_ci95"][1] - r) for t, r in zip(tasks, rates)]
    fig, ax = plt.subplots(figsize=(max(4, 0.8 * len(tasks) + 2), 3.5))
    ax.bar(tasks, rates, yerr=[lo, hi], capsize=4, color="tab:blue")
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success rate (Wilson 95%)")
    ax.set_title(f"{title}: {metrics['success_rate']:.1%} of {metrics['episodes']}")
    ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def flat_metrics(metrics: dict[str, Any]) -> dict[str, float]:
    """The scalars of a rollout's metrics, as MLflow and a sweep's objectives name them."""
    flat = {
        k: metrics[k] for k in ("success_rate", "mean_task_success", "mean_episode_length", "budget_used")
    }
    flat["success_lower95"] = metrics["success_ci95"][0]  # the Wilson 95% lower bound
    flat.update({f"success/{t}": m["success_rate"] for t, m in metrics["per_task"].items()})
    for key in ("p50", "p95"):
        if key in metrics["policy_latency_ms"]:
            flat[f"policy_latency_ms/{key}"] = metrics["policy_latency_ms"][key]
    return flat


def _log_mlflow(
    cfg: DictConfig,
    run_dir: Path,
    log_path: Path,
    name: str,
    settings: dict,
    metrics: dict,
    training: tuple[str, str] | None,
) -> None:
    """The evaluation's own run (its artifacts: videos, chart, episode log) and its results onto the training
    run of the policy it evaluated (``eval/<benchmark>/<method>/...``), where that run is known."""
    from mlflow import MlflowClient

    from acot.train import tracking as T
    from acot.train.registry import log_evaluation

    tracking = tracking_config(cfg)
    uri = tracking.tracking_uri
    tags = run_tags(cfg, "rollout")
    # The run record sits beside its log: re-running the same evaluation continues the same MLflow run.
    record_dir = log_path.with_suffix("")
    run_id = T.start_run(
        uri, tracking.experiment, record_dir, name, settings, tags, parent_run(cfg, tracking, tags)
    )
    client = MlflowClient(uri)
    flat = flat_metrics(metrics)
    for key, value in flat.items():
        client.log_metric(run_id, key, float(value))
    if training is not None:
        client.set_tag(run_id, "training_run_id", training[1])
        prefix = f"eval/{metrics['benchmark']}/{metrics['method']}"
        success = {f"{prefix}/success_rate": f"{metrics['success_rate']:.4f}"}
        log_evaluation(training[0], training[1], prefix, flat, {**success, f"{prefix}/run_id": run_id})
    artifacts = [
        (None, run_dir / "success.png"),
        (None, log_path),
        ("videos", run_dir / "videos"),
    ]
    T.finish_run(uri, run_id, artifacts)


def _server_fingerprint(url: str, spec) -> dict[str, Any]:
    """Fails fast on an unreachable or mismatched server; its metadata (weights digest included) keys the log."""
    from acot.serve.client import ServerPolicy

    remote = ServerPolicy(url)
    try:
        metadata = remote.metadata
    except ConnectionError as e:  # at start-up, a wrong address or a server not started: the user's to fix
        raise ValueError(str(e)) from e
    finally:
        remote.close()
    served = (metadata.get("action_space"), metadata.get("action_dim"))
    if served != (spec.action_space.kind, spec.action_space.dim):
        raise ValueError(
            f"the policy at {url} acts in {served[0]} x {served[1]} (benchmark {metadata.get('benchmark')}), "
            f"benchmark {spec.name} in {spec.action_space.kind} x {spec.action_space.dim}: serve a policy "
            f"trained for {spec.name}, or roll out on the benchmark it was trained for"
        )
    log.info("policy server %s: %s", url, metadata)
    return {"url": url, **{k: v for k, v in metadata.items() if k != "aliases"}}


def main(cfg: DictConfig) -> int:
    evaluate(cfg)
    return 0


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Roll the policy out -> the metrics written to `output` (a sweep trial calls this on its own Ray)."""
    spec = dataset_spec(cfg)
    settings = plain(cfg.rollout)
    env, run_dir = settings.pop("env", None), Path(settings.pop("dir"))
    if env is None:
        raise ValueError(
            "rollout.env is missing: pick an evaluation suite, e.g. rollout=sim or rollout=libero"
        )
    if env.get("kind") == REAL_ROBOT:
        raise ValueError(
            f"benchmark {spec.name} is a real robot: there is no simulator to roll a policy out in. Score it "
            f"open loop on held-out episodes instead: acot openloop benchmark={spec.name} policy=<dir> "
            "dataset=<LeRobot root> output=<json>"
        )
    rollout = from_dict(RolloutConfig, settings, "rollout")
    suite = build_suite(env, spec)
    output = required_path(cfg, "output", example="metrics/rollout.json")

    fingerprint: dict[str, Any] = {
        "benchmark": spec.name,
        "suite": suite.describe(),
        "method": rollout.method,
        "replan_steps": rollout.replan_steps,
        "seed": rollout.seed,
    }
    policy, training = None, None
    if rollout.method == "server":
        fingerprint.update(server=_server_fingerprint(rollout.server, spec))
    if rollout.method == "policy":
        policy_dir, training = resolve_policy(cfg)
        inference, safety = policy_settings(cfg)
        if inference.compile != "none":  # the policy actor's fixed batch shape compiles at load too
            warm = tuple(sorted({*inference.warmup_batches, rollout.batch_rows}))
            inference = dataclasses.replace(inference, warmup_batches=warm)
        policy = PolicySource(str(policy_dir), spec, inference, safety)
        # how it runs, not what it computes, stays out of the fingerprint (eager: as before the option existed)
        settings = {k: v for k, v in to_dict(inference).items() if k not in ("device", "warmup_batches")}
        if settings["compile"] == "none":
            del settings["compile"]
        fingerprint.update(
            policy={"dir": str(policy_dir), "sha256": weights_digest(policy_dir)},
            inference=settings,
            safety=to_dict(safety),
            batch_rows=rollout.batch_rows,
        )
    # One log per distinct evaluation: a new policy or setting starts afresh (DVC keeps the directory, so an
    # interrupted `dvc repro` resumes), and the log's header still guards against edits and collisions.
    digest = hashlib.sha256(json.dumps(fingerprint, sort_keys=True).encode()).hexdigest()[:12]
    log_file = ResultLog(run_dir / f"episodes-{digest}.jsonl", fingerprint)
    log.info(
        "%s: %d tasks x %d trials, method %s",
        suite.name,
        len(suite.tasks()),
        rollout.episodes,
        rollout.method,
    )

    started = False
    if rollout.workers > 0:
        import ray

        if not ray.is_initialized():  # a caller (a sweep trial) may run us on its own Ray
            ray.init(
                address="local", num_cpus=max(rollout.workers, os.cpu_count() or 1), include_dashboard=False
            )
            started = True
    try:
        results = run_rollouts(
            suite,
            rollout,
            log_file,
            space=spec.action_space,
            horizon=spec.chunk.action_horizon,
            policy=policy,
            video_dir=run_dir / "videos",
            video_key=spec.features.image_features[0],
        )
    finally:
        if started:
            ray.shutdown()
    metrics = {"benchmark": spec.name, "suite": suite.name, "method": rollout.method, **summarize(results)}
    write_json(output, metrics)
    success_chart(metrics, f"{spec.name} / {rollout.method}", run_dir / "success.png")
    name = f"rollout-{spec.name}-{rollout.method}"
    _log_mlflow(cfg, run_dir, log_file.path, name, fingerprint, metrics, training)
    per_task = ", ".join(f"{t} {m['success_rate']:.0%}" for t, m in metrics["per_task"].items())
    log.info(
        "success %.1f%% over %d episodes (%s)", 100 * metrics["success_rate"], metrics["episodes"], per_task
    )
    return metrics
