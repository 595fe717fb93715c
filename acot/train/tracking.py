"""MLflow tracking of a training run: one MLflow run per training run, resumed across restarts.

The driver (the process that launches training) checks the tracking server, creates or resumes the MLflow run
and records its id in ``<run>/mlflow_run.json``; rank 0 of the worker group logs metrics into that run id; the
driver logs the artifacts and closes the run. A restarted worker group, or the same command run again, finds
the id and continues the same MLflow run instead of scattering one training over several.

Also here: the metric history every run keeps as ``<run>/history.jsonl`` (independent of MLflow) and the
loss-curve plot drawn from it.
"""

from __future__ import annotations

import json
import math
import time
import urllib.error
import urllib.request
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from acot.jsonio import write_json

RUN_FILE = "mlflow_run.json"
HISTORY_FILE = "history.jsonl"


class MetricSink(Protocol):
    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None: ...


# ---------------------------------------------------------------------------------------------------------------
# Server checks and the run's lifecycle (driver side)
# ---------------------------------------------------------------------------------------------------------------


def check_tracking_uri(uri: str, timeout_s: float = 5.0) -> None:
    """Fail fast, with the fix, when the tracking store cannot be used; MLflow itself would retry for minutes."""
    if uri.startswith(("http://", "https://")):
        try:
            with urllib.request.urlopen(uri.rstrip("/") + "/health", timeout=timeout_s) as response:
                if response.status != 200:
                    raise ValueError(f"status {response.status}")
        except (urllib.error.URLError, OSError, ValueError) as e:
            raise ValueError(
                f"MLflow tracking server {uri} is unreachable ({e}); start it (`mlflow server --host 127.0.0.1 "
                f"--port 5000`) or set mlflow.tracking_uri to a reachable server or sqlite:////abs/path/mlflow.db"
            ) from None
    elif uri.startswith("sqlite:///"):
        path = Path(uri.removeprefix("sqlite:///"))
        if not path.is_absolute():
            raise ValueError(
                f"mlflow.tracking_uri={uri} is relative; Ray workers and DVC run elsewhere, so give an absolute "
                "path (four slashes: sqlite:////abs/path/mlflow.db)"
            )
        if not path.parent.is_dir():
            raise ValueError(f"mlflow.tracking_uri={uri}: directory {path.parent} does not exist")
    else:
        raise ValueError(
            f"mlflow.tracking_uri={uri!r} is not supported: use http(s)://host:port or sqlite:////abs/mlflow.db "
            "(MLflow 3.18 rejects file: stores)"
        )


def flatten(config: Mapping[str, Any], prefix: str = "") -> dict[str, str]:
    """Nested config -> {"train.optim.lr": "5e-05", ...} (MLflow params are flat strings of <= 6000 chars)."""
    flat: dict[str, str] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            flat.update(flatten(value, name + "."))
        else:
            flat[name] = json.dumps(value)[:6000] if isinstance(value, list | tuple) else str(value)
    return flat


def experiment_id(client, experiment: str) -> str:
    found = client.get_experiment_by_name(experiment)
    return found.experiment_id if found else client.create_experiment(experiment)


def start_run(
    uri: str,
    experiment: str,
    run_dir: Path,
    run_name: str,
    params: Mapping[str, Any],
    tags: Mapping[str, str],
    parent_run_id: str | None = None,
) -> str:
    """Create the MLflow run of this training run (nested under ``parent_run_id`` when given), or return the
    existing one's id (resume). -> run id."""
    from mlflow import MlflowClient

    check_tracking_uri(uri)
    record = Path(run_dir) / RUN_FILE
    client = MlflowClient(uri)
    if record.is_file():
        saved = json.loads(record.read_text())
        if saved.get("tracking_uri") == uri:
            client.update_run(saved["run_id"], status="RUNNING")
            if parent_run_id:  # resumed under a new parent (a sweep trial's next attempt): nest it there now
                client.set_tag(saved["run_id"], "mlflow.parentRunId", parent_run_id)
            return saved["run_id"]
    tags = {**tags, **({"mlflow.parentRunId": parent_run_id} if parent_run_id else {})}
    run = client.create_run(experiment_id(client, experiment), run_name=run_name, tags=tags)
    flat = flatten(params)
    items = list(flat.items())
    from mlflow.entities import Param

    for i in range(0, len(items), 100):  # log_batch takes at most 100 params per call
        client.log_batch(run.info.run_id, params=[Param(k, v) for k, v in items[i : i + 100]])
    write_json(record, {"tracking_uri": uri, "run_id": run.info.run_id, "experiment": experiment})
    return run.info.run_id


PIPELINE_KEY = "acot.pipeline_key"  # the tag that identifies a pipeline's parent run


def pipeline_run(uri: str, experiment: str, key: str, name: str, tags: Mapping[str, str]) -> str:
    """The parent run of the pipeline identified by ``key``, created by the first stage that asks. -> id."""
    from mlflow import MlflowClient

    check_tracking_uri(uri)
    client = MlflowClient(uri)
    exp = experiment_id(client, experiment)
    found = client.search_runs([exp], filter_string=f"tags.`{PIPELINE_KEY}` = '{key}'", max_results=1)
    if found:
        return found[0].info.run_id
    run = client.create_run(exp, run_name=name, tags={**tags, PIPELINE_KEY: key, "stage": "pipeline"})
    client.set_terminated(run.info.run_id)  # a grouping run: its stages nest under it and carry the results
    return run.info.run_id


def finish_run(
    uri: str, run_id: str, artifacts: Sequence[tuple[str | None, Path]] = (), status: str = "FINISHED"
) -> None:
    """Log (artifact sub-path or None for the root, file or directory) pairs and close the run."""
    from mlflow import MlflowClient

    client = MlflowClient(uri)
    for sub, path in artifacts:
        path = Path(path)
        if path.is_dir():
            client.log_artifacts(run_id, str(path), artifact_path=sub or None)
        elif path.is_file():
            client.log_artifact(run_id, str(path), artifact_path=sub or None)
    client.set_terminated(run_id, status=status)


def system_metrics(uri: str, run_id: str, interval_s: float = 10.0):
    """MLflow's monitor of this machine's CPU, memory, disk and (with pynvml) GPU use, logged into the run
    every ``interval_s`` until ``.finish()``; None where MLflow cannot sample (psutil missing)."""
    try:
        from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor
    except ImportError:
        return None
    # resume_logging: a resumed run's system/* series continue after their last step instead of overlapping
    monitor = SystemMetricsMonitor(
        run_id, sampling_interval=interval_s, resume_logging=True, tracking_uri=uri
    )
    monitor.start()
    return monitor


class MlflowSink:
    """Metric logging into an existing run (rank 0 of the worker group)."""

    def __init__(self, uri: str, run_id: str):
        from mlflow import MlflowClient

        self.client, self.run_id = MlflowClient(uri), run_id

    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        batch = [Metric(k, float(v), now, step) for k, v in metrics.items() if math.isfinite(float(v))]
        self.client.log_batch(self.run_id, metrics=batch)


# ---------------------------------------------------------------------------------------------------------------
# History and loss curves
# ---------------------------------------------------------------------------------------------------------------


class HistorySink:
    """Appends {"step": s, **metrics} lines to ``<run>/history.jsonl``."""

    def __init__(self, run_dir: Path):
        self.path = Path(run_dir) / HISTORY_FILE

    def log_metrics(self, metrics: Mapping[str, float], step: int) -> None:
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, **{k: float(v) for k, v in metrics.items()}}) + "\n")


def read_history(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """metric -> [(step, value)], the last value per step winning (steps replayed after a resume)."""
    path = Path(run_dir) / HISTORY_FILE
    series: dict[str, dict[int, float]] = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            row = json.loads(line)
            step = row.pop("step")
            for key, value in row.items():
                series.setdefault(key, {})[step] = value
    return {key: sorted(values.items()) for key, values in series.items()}


def plot_loss_curves(run_dir: Path, out: Path) -> Path:
    """Training losses (log scale) and validation metrics against the step, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    history = read_history(run_dir)
    fig, (ax_loss, ax_val) = plt.subplots(1, 2, figsize=(11, 4))
    for key in ("loss", "action_flow", "ear_flow", "aux", "val/loss"):
        if history.get(key) and any(v for _, v in history[key]):
            steps, values = zip(*history[key])
            ax_loss.plot(steps, values, label=key)
    ax_loss.set_yscale("log")
    ax_loss.set_xlabel("step")
    ax_loss.legend()
    ax_loss.set_title("flow-matching losses")
    for key in ("val/action_mse", "val/gripper_accuracy"):
        if history.get(key):
            steps, values = zip(*history[key])
            ax_val.plot(steps, values, marker="o", label=key)
    ax_val.set_xlabel("step")
    ax_val.legend()
    ax_val.set_title("open-loop validation (EMA weights)")
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100)
    plt.close(fig)
    return out
