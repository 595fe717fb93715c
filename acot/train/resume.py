"""Whether a run directory's checkpoints can be resumed by a configuration, and clearing them when not.

A checkpoint records the resolved config that wrote it (model, train, the dataset's fingerprint); a run resumes
only under the same one, up to the fields in ``RESUMABLE``, which change when or how long it trains, not what.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

from acot.train.checkpoint import latest_checkpoint, read_checkpoint_config

if TYPE_CHECKING:
    from acot.train.loop import TrainJob

log = logging.getLogger(__name__)

# Config fields that may change between a run and its resumption (they do not change what is learned).
RESUMABLE = ("steps", "fail_at_step", "log_every", "eval_every", "checkpoint", "data.loader_workers")
INIT_REPORT = "init_report.json"  # the pi0.5 mapping report of model.init, written by rank 0


# what a training run leaves in its directory besides the exported policy (cleared by a restart)
RUN_STATE = ("checkpoints", "ray", "history.jsonl", "train_result.json", INIT_REPORT, "mlflow_run.json")


def clear_stale_run(job: TrainJob) -> bool:
    """With train.checkpoint.on_mismatch=restart: if the run directory's checkpoints belong to another
    configuration, remove the directory's training state (checkpoints, history, the MLflow run record, ...) so
    the run starts afresh. -> whether it did. Called by the driver before anything else touches the run."""
    import shutil

    run_dir = Path(job.run_dir)
    latest = latest_checkpoint(run_dir / "checkpoints")
    if job.train.checkpoint.on_mismatch != "restart" or latest is None:
        return False
    try:
        check_resumable(read_checkpoint_config(latest), job.resolved_config(), latest)
        if int(latest.name.rsplit("_", 1)[-1]) < job.train.steps:
            return False  # an interrupted run of this config: resume it
        # a finished run asked to train again: under DVC an input the config does not name changed (the code)
        log.warning("train.checkpoint.on_mismatch=restart: %s is a finished run; training afresh", latest)
    except ValueError as e:
        log.warning("train.checkpoint.on_mismatch=restart: %s; starting afresh", str(e).split(";")[0])
    for name in RUN_STATE:
        path = run_dir / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    for marker in run_dir.glob("fault_injected_at_*"):
        marker.unlink()
    return True


def check_resumable(saved: dict, current: dict, path: Path) -> None:
    def strip(c: dict) -> dict:
        c = json.loads(json.dumps(c))
        for key in RESUMABLE:
            parent, _, leaf = ("train." + key).rpartition(".")
            node = c
            for part in parent.split("."):
                node = node.get(part, {})
            node.pop(leaf, None)
        return c

    if strip(saved) != strip(current):
        diff = _diff(strip(saved), strip(current))
        raise ValueError(
            f"{path} was written by a different configuration ({diff}); resuming would mix two experiments. "
            "Use a new output= directory, or delete its checkpoints/ to start over."
        )


def _diff(a: Any, b: Any, path: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if a.get(key) != b.get(key):
                return _diff(a.get(key), b.get(key), f"{path}.{key}" if path else key)
    return f"{path}: {a!r} -> {b!r}"
