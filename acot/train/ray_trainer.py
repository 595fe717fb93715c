"""Ray Train V2 wiring: a TorchTrainer whose workers each run ``loop.train`` (DDP, or FSDP2 for large presets).

Embedded use starts a private local Ray (``ray.init(address="local")``: never silently attaches to a cluster
named by RAY_ADDRESS or a running ``ray start``); ``ray.address=auto`` uses the existing cluster (also the
entrypoint of a Ray Jobs submission: ``acot train ... ray.address=auto``), and a caller that already initialised
Ray keeps its connection. The run directory must then be on storage every node sees,
since checkpoints, the frame cache and the MLflow run record live there.

Fault tolerance: ``FailureConfig(max_failures)`` restarts the whole worker group after a worker dies; each
restarted worker calls ``loop.train`` again, which resumes from the newest complete checkpoint in
``<run>/checkpoints``. Re-running the same command finds the same checkpoints, so it resumes the same way.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

from acot.train.config import RayConfig
from acot.train.loop import RESULT_FILE, TrainJob

log = logging.getLogger(__name__)


def _worker(config: dict[str, Any]) -> None:
    """``train_loop_per_worker``: runs on every worker, with the process group already initialised."""
    import ray.train
    import ray.train.torch
    import torch

    from acot.train.loop import Dist, train

    torch.set_num_threads(max(1, int(config["threads"])))
    device = ray.train.torch.get_device()
    if device.type == "cuda":
        torch.cuda.set_device(device)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    train(config["job"], Dist.current(device))


def _init_ray(cfg: RayConfig) -> bool:
    """Connect to (or start) Ray; -> whether this call started it (and so should shut it down)."""
    import ray

    if ray.is_initialized():  # a caller that set Ray up itself
        return False
    address = cfg.address or "local"
    env = runtime_env(local=cfg.address is None)
    ray.init(address=address, runtime_env=env, include_dashboard=False, log_to_driver=True)
    return True


def runtime_env(local: bool = False) -> dict[str, Any]:
    """The job's Ray runtime env: the driver's offline/tracking settings (workers inherit the driver's
    environment only through it) and a setup hook that quiets Ray's internals. ``local``: for the private Ray
    this process starts, which no autoscaler drains: Ray Train's preemption watcher would be one more actor
    process to start per run (seconds of a small machine's start-up, docs/performance.md) with nothing to watch.
    A cluster (``ray.address=auto``, a job's entrypoint) keeps it."""
    keep = (
        "HF_LEROBOT_HOME",
        "HF_HUB_OFFLINE",
        "MLFLOW_TRACKING_URI",
        "MLFLOW_DISABLE_TELEMETRY",
        "MUJOCO_GL",
        "ACOT_CONFIG_DIR",  # a sweep's trials compose their configs in Ray workers
    )
    env_vars = {k: os.environ[k] for k in keep if k in os.environ}
    if local:
        env_vars["RAY_TRAIN_ENABLE_PREEMPTION_WATCHER"] = "0"
    return {
        "env_vars": env_vars,
        "worker_process_setup_hook": f"{__name__}.quiet_ray_internals",
    }


# Without the dashboard (we never start it: it costs a core here) Ray's state API is absent, and Train's
# placement-group cleaner warns about that every second for the whole run, burying the training log
# (docs/performance.md).
_NOISY_LOGGERS = ("ray.train.v2._internal.execution.controller.placement_group_cleaner",)


def quiet_ray_internals() -> None:
    """``worker_process_setup_hook``: runs in every Ray worker process of an embedded run."""
    for name in _NOISY_LOGGERS:
        logging.getLogger(name).setLevel(logging.ERROR)


def _probe() -> str:
    import acot  # the worker runs our environment

    return acot.__file__


def check_workers_start(timeout_s: float | None = None) -> None:
    """A Ray worker process must start and import acot within a bounded time. When it cannot (an environment
    the workers lack: e.g. Ray's uv integration starting them in a fresh, empty venv), Ray retries starting it
    without end and the training would wait forever; this turns that into an error with the fix."""
    import ray

    timeout_s = timeout_s or float(os.environ.get("ACOT_WORKER_START_TIMEOUT_S", 180))
    ref = ray.remote(num_cpus=0, max_retries=0)(_probe).remote()
    try:
        ray.get(ref, timeout=timeout_s)
    except ray.exceptions.GetTimeoutError:
        ray.cancel(ref, force=True)
        raise RuntimeError(
            f"no Ray worker started within {timeout_s:.0f} s (ACOT_WORKER_START_TIMEOUT_S): the workers cannot "
            "start the project's environment. Look for ModuleNotFoundError in the raylet log above; start acot "
            "from its locked environment (.venv/bin/acot, or `uv run` without RAY_ENABLE_UV_RUN_RUNTIME_ENV=1), "
            "and on a cluster make sure every node has the locked environment (infra/)"
        ) from None


def scaling_config(cfg: RayConfig):
    from ray.train import ScalingConfig

    resources = dict(cfg.resources_per_worker or {"CPU": cfg.cpus_per_worker})
    if cfg.use_gpu:
        resources.setdefault("GPU", 1)
    return ScalingConfig(
        num_workers=cfg.num_workers,
        use_gpu=cfg.use_gpu,
        resources_per_worker=resources,
        placement_strategy=cfg.placement.upper(),
    )


def run_ray_training(job: TrainJob, cfg: RayConfig) -> dict[str, Any]:
    """Train with ``cfg.num_workers`` Ray workers; -> the run's result (``<run>/train_result.json``)."""
    if cfg.parallel == "fsdp2" and not cfg.use_gpu:
        log.warning(
            "ray.parallel=fsdp2 on CPU (gloo): correct but slow; it pays off for the full preset on GPUs"
        )
    started = _init_ray(cfg)
    try:
        from acot.cluster.storage import check_shared

        check_workers_start()
        nodes = check_shared(Path(job.run_dir).resolve())  # on a multi-node cluster: every node must see it
        if nodes > 1:
            log.info("run directory %s is visible on all %d nodes", job.run_dir, nodes)
        return _fit(job, cfg)
    finally:
        if started:
            import ray

            ray.shutdown()


def _fit(job: TrainJob, cfg: RayConfig) -> dict[str, Any]:
    from ray.train import FailureConfig, RunConfig
    from ray.train.torch import TorchConfig, TorchTrainer

    run_dir = Path(job.run_dir).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / RESULT_FILE).unlink(missing_ok=True)
    threads = (cfg.resources_per_worker or {}).get("CPU", cfg.cpus_per_worker)
    trainer = TorchTrainer(
        _worker,
        train_loop_config={"job": job, "threads": threads},
        scaling_config=scaling_config(cfg),
        torch_config=TorchConfig(backend="nccl" if cfg.use_gpu else "gloo"),
        run_config=RunConfig(
            name=cfg.run_name or run_dir.name,
            storage_path=str(run_dir / "ray"),
            failure_config=FailureConfig(max_failures=cfg.max_failures),
        ),
    )
    trainer.fit()  # raises TrainingFailedError once max_failures restarts are used up
    result_file = run_dir / RESULT_FILE
    if not result_file.is_file():
        raise RuntimeError(f"training finished without writing {result_file}; see the worker logs above")
    return json.loads(result_file.read_text())
