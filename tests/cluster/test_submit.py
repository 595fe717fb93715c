"""`acot submit` / `acot jobs` against a real Ray head on loopback (`ray start --head`, the job server of
`ray[default]`, token authentication as Ray 2.61 sets it up) and a real `mlflow server`: a tiny training
submitted and followed to its outputs and MLflow run, a failing job's non-zero exit with the failure in its
log, `--no-wait` + status + stop, a sweep submitted the same way, the checks that fail before any upload; and
`acot train` started under `uv run`, which used to hang on workers that could not import Ray."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import TINY_TRAIN, free_port, stop_ray_node, wait_http

pytestmark = pytest.mark.timeout(600)

ROOT = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent
TINY = [*TINY_TRAIN, "train.steps=4", "mlflow.system_metrics=null"]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from acot.configs import from_dict
    from acot.data.spec import DatasetSpec
    from acot.data.stats import compute_stats, lerobot_episode_source, save_stats
    from tests.data.lerobot_fixtures import make_lerobot_dataset
    from tests.train.conftest import SPEC

    base = tmp_path_factory.mktemp("submit_data")
    os.environ.setdefault("HF_LEROBOT_HOME", str(base / "hf"))
    spec = from_dict(DatasetSpec, SPEC)
    root = make_lerobot_dataset(base / "lerobot", spec, num_episodes=4, length=30)
    save_stats(compute_stats(lerobot_episode_source(root, spec.chunk)), base / "stats.json")
    return [f"dataset={root}", f"stats={base / 'stats.json'}"]


@pytest.fixture(scope="module")
def head(tmp_path_factory):
    """`ray start --head --block` on loopback with its dashboard (the job server) -> its URL."""
    temp = Path("/tmp") / f"acot-ray-{os.getpid()}"  # Ray's socket paths must stay short
    port, dashboard = free_port(), free_port()
    env = {**os.environ, "PATH": f"{VENV_BIN}:{os.environ['PATH']}", "RAY_ENABLE_UV_RUN_RUNTIME_ENV": "0"}
    cmd = [
        str(VENV_BIN / "ray"), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
        f"--ray-client-server-port={free_port()}",  # not the default 10001: another cluster here may hold it
        "--dashboard-host=127.0.0.1", f"--dashboard-port={dashboard}", "--include-dashboard=true",
        f"--temp-dir={temp}", "--disable-usage-stats",
    ]  # fmt: skip
    log = (tmp_path_factory.mktemp("ray_head") / "head.log").open("w")
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{dashboard}"
    wait_http(url + "/api/version", proc, "ray head", timeout_s=120)
    yield url
    stop_ray_node(proc)
    shutil.rmtree(temp, ignore_errors=True)


def _acot(*args: str, timeout: float = 400, **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "PATH": f"{VENV_BIN}:{os.environ['PATH']}"}
    return subprocess.run(
        [sys.executable, "-m", "pipelines.cli", *args], cwd=ROOT, env=env, capture_output=True, text=True,
        timeout=timeout, **kw,
    )  # fmt: skip


@pytest.fixture(scope="module")
def submitted_training(head, data, mlflow_server, tmp_path_factory):
    """A tiny training submitted as a job and followed to its end -> (the `acot submit` result, its output)."""
    out = tmp_path_factory.mktemp("submitted") / "run"
    result = _acot("submit", "--address", head, "--", "train", *TINY, *data, f"output={out}",
                   f"mlflow.tracking_uri={mlflow_server}")  # fmt: skip
    return result, out


def test_submit_a_training_and_find_its_outputs_and_mlflow_run(head, submitted_training, mlflow_server):
    result, out = submitted_training
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert "trained 4 steps" in result.stdout  # the job's log, streamed here
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["final_step"] == 4 and (out / "policy" / "model.safetensors").is_file()
    import mlflow

    run = mlflow.MlflowClient(mlflow_server).get_run(metrics["mlflow_run_id"])
    assert run.info.status == "FINISHED" and run.data.params["train.steps"] == "4"
    assert "loss" in run.data.metrics
    client = mlflow.MlflowClient(mlflow_server)
    assert {"config.yaml", "metrics.json", "policy"} <= {a.path for a in client.list_artifacts(run.info.run_id)}
    # the job's metadata: who submitted which command from which commit
    from ray.job_submission import JobSubmissionClient

    (job,) = [j for j in JobSubmissionClient(head).list_jobs() if (j.metadata or {}).get("acot_command", "").startswith("train ") and f"output={out} " in j.metadata["acot_command"]]  # fmt: skip
    assert job.metadata["git_commit"] and job.metadata["user"] and str(job.status) == "SUCCEEDED"
    assert job.entrypoint.startswith("python -m pipelines.cli train ") and job.entrypoint.endswith("ray.address=auto")
    # the job is a parent run: the training run nests under it, and it ended as the job did
    parent = client.get_run(run.data.tags["mlflow.parentRunId"])
    assert parent.info.run_id == job.metadata["mlflow_run_id"] and parent.info.status == "FINISHED"
    assert parent.data.tags["stage"] == "job" and parent.data.tags["ray.submission_id"] == job.submission_id
    assert parent.data.tags["ray.job_status"] == "SUCCEEDED" and parent.info.run_name == f"job {job.submission_id}"


@pytest.mark.slow  # a second job (~25 s); an evaluation landing on its training run is also in tests/train/test_mlflow.py
def test_an_evaluation_submitted_as_a_job_lands_on_the_training_run(head, submitted_training, data, mlflow_server, tmp_path):  # fmt: skip
    result, out = submitted_training
    assert result.returncode == 0, result.stderr[-3000:]
    dataset = next(d for d in data if d.startswith("dataset="))
    scored = _acot("submit", "--address", head, "--", "openloop", *TINY[:5], dataset, f"policy={out / 'policy'}",
                   f"output={tmp_path / 'openloop.json'}", "openloop.stride=10", "train.data.val_fraction=0.25",
                   f"mlflow.tracking_uri={mlflow_server}")  # fmt: skip
    assert scored.returncode == 0, scored.stdout[-3000:] + scored.stderr[-2000:]
    import mlflow

    mse = json.loads((tmp_path / "openloop.json").read_text())["mse"]
    trained = mlflow.MlflowClient(mlflow_server).get_run(json.loads((out / "metrics.json").read_text())["mlflow_run_id"])
    assert trained.data.metrics["eval/sim/openloop/mse"] == pytest.approx(mse)


def test_a_failing_job_exits_non_zero_with_its_failure(head, data, tmp_path):
    """The dataset path is the cluster's (not checked here): the job fails there, and says why."""
    stats = next(d for d in data if d.startswith("stats="))
    result = _acot("submit", "--address", head, "--", "train", *TINY, "dataset=/nonexistent/lerobot", stats,
                   f"output={tmp_path / 'run'}", f"mlflow.tracking_uri=sqlite:///{tmp_path / 'm.db'}")  # fmt: skip
    assert result.returncode == 1
    assert "dataset=/nonexistent/lerobot does not exist" in result.stdout and "FAILED" in result.stderr
    import mlflow

    store = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'm.db'}")
    (job,) = store.search_runs([store.get_experiment_by_name("acot/sim").experiment_id], "tags.stage = 'job'")
    assert job.info.status == "FAILED" and job.data.tags["ray.job_status"] == "FAILED"


def test_no_wait_then_status_logs_and_stop(head, data, tmp_path):
    result = _acot("submit", "--address", head, "--no-wait", "--", "train", *TINY, *data,
                   "train.steps=100000", f"output={tmp_path / 'run'}",
                   f"mlflow.tracking_uri=sqlite:///{tmp_path / 'm.db'}")  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    job_id = result.stdout.strip().splitlines()[-1]
    assert job_id.startswith("acot-train-")
    listed = _acot("jobs", "--address", head)
    assert job_id in listed.stdout
    status = _acot("jobs", "--address", head, "status", job_id)
    assert status.returncode == 0 and any(s in status.stdout for s in ("PENDING", "RUNNING"))
    import mlflow

    store = mlflow.MlflowClient(f"sqlite:///{tmp_path / 'm.db'}")
    (job,) = store.search_runs([store.get_experiment_by_name("acot/sim").experiment_id], "tags.stage = 'job'")
    assert job.info.status == "RUNNING" and job.data.tags["ray.submission_id"] == job_id
    stopped = _acot("jobs", "--address", head, "stop", job_id, timeout=120)
    assert stopped.returncode == 1 and "STOPPED" in stopped.stderr
    assert store.get_run(job.info.run_id).info.status == "KILLED"  # `acot jobs stop` saw it end
    logs = _acot("jobs", "--address", head, "logs", job_id)
    assert logs.returncode == 0


def test_submit_a_sweep(head, data, mlflow_server, tmp_path):
    """The CI smoke study (~1.5 min; the whole study with failures, a kill and its resume is -m slow in
    tests/sweep/test_sweep_study.py): submitted as a job, trials on the cluster's Ray, pruned from rank 0."""
    sweeps, archive = tmp_path / "sweeps", tmp_path / "archive"
    result = _acot("submit", "--address", head, "--", "sweep", "sweep=smoke", *TINY, *data,
                   "train.optim.warmup_steps=0", f"sweep.dir={sweeps}", f"sweep.archive={archive}",
                   f"mlflow.tracking_uri={mlflow_server}")  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    summary = (sweeps / "sim-smoke" / "report" / "summary.md").read_text()
    assert "1 complete, 1 pruned, 0 failed, 2 invalid" in summary, summary
    import optuna

    journal = optuna.storages.journal.JournalFileBackend(str(archive / "sim-smoke" / "study.journal"))
    study = optuna.load_study(study_name="sim-smoke", storage=optuna.storages.JournalStorage(journal))
    states = sorted(t.state.name for t in study.trials)
    assert states == ["COMPLETE", "FAIL", "FAIL", "PRUNED"], states  # the pruned trial is not COMPLETE
    (pruned,) = [t for t in study.trials if t.state.name == "PRUNED"]
    assert pruned.params["train.optim.lr"] == 0.3 and pruned.user_attrs["pruned_at_step"] == 2
    assert (archive / "sim-smoke" / "report" / "best.yaml").is_file()
    assert "study sim-smoke (grid)" in (archive / "sim-smoke" / "sweep.log").read_text()  # the sweep's own log
    assert "trained 4 steps" in (sweeps / "sim-smoke" / "trial_0" / "trial.log").read_text()  # the trial's
    import mlflow

    mlflow.set_tracking_uri(mlflow_server)
    runs = mlflow.search_runs(experiment_names=["acot/sim"], filter_string="tags.`optuna.study` = 'sim-smoke'")
    (parent,) = runs[runs["tags.stage"] == "sweep"]["run_id"]
    assert (runs["tags.mlflow.parentRunId"] == parent).sum() == 4  # one child per trial
    (study,) = runs[runs["tags.stage"] == "sweep"]["tags.mlflow.parentRunId"]  # the study under the job's run
    assert mlflow.get_run(study).data.tags["stage"] == "job"


def test_checks_that_fail_before_any_upload(head, data, tmp_path):
    dead = f"http://127.0.0.1:{free_port()}"
    result = _acot("submit", "--address", head, "--", "train", *TINY, *data, f"output={tmp_path / 'r'}",
                   f"mlflow.tracking_uri={dead}")  # fmt: skip
    assert result.returncode == 2 and "unreachable" in result.stderr and "mlflow server" in result.stderr
    typo = _acot("submit", "--address", head, "--", "train", "model.variantt=iar")
    assert typo.returncode == 2 and "Did you mean 'model.variant'" in typo.stderr
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    missing = subprocess.run([sys.executable, "-m", "pipelines.cli", "submit", "--", "model-info"], cwd=ROOT,
                             env=env, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert missing.returncode == 2 and "no cluster to submit to" in missing.stderr


def test_cluster_profiles(tmp_path):
    from types import SimpleNamespace

    from pipelines.submit import _profile, connect

    assert _profile(SimpleNamespace(profile="local"))["address"] == "http://127.0.0.1:8265"
    with pytest.raises(ValueError, match="no cluster profile 'nope'.*profiles: local"):
        _profile(SimpleNamespace(profile="nope"))
    with pytest.raises(ValueError, match="needs the dashboard URL"):
        connect(SimpleNamespace(address="127.0.0.1:6379", profile=None))


def test_package_size_is_checked_before_upload(tmp_path):
    from acot.cluster.jobs import check_package_size, package_files

    (tmp_path / "acot").mkdir()
    (tmp_path / "acot" / "x.py").write_text("print(1)\n")
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "huge.bin").write_bytes(b"0" * 4096)  # data/ is never uploaded
    (tmp_path / "big.ckpt").write_bytes(b"0" * 3000)
    assert sorted(p.name for p in package_files(tmp_path)) == ["big.ckpt", "x.py"]
    assert check_package_size(tmp_path, limit=4000) == 3009
    with pytest.raises(ValueError, match="over Ray's .* limit; largest: big.ckpt"):
        check_package_size(tmp_path, limit=2000)


@pytest.mark.slow  # a training under `uv run` (~1 min)
def test_train_under_uv_run_does_not_hang(data, tmp_path):
    """Ray's uv integration would start each worker with `uv run --no-sync` in a fresh, empty environment."""
    uv = shutil.which("uv")
    if uv is None:
        pytest.fail("uv is missing; scripts/env.sh installs it")
    # as a user runs it: the project's own .venv, nothing pointing uv elsewhere
    env = {k: v for k, v in os.environ.items() if k not in ("UV_PROJECT_ENVIRONMENT", "RAY_ENABLE_UV_RUN_RUNTIME_ENV")}
    cmd = [uv, "run", "--frozen", "--no-sync", "acot", "train", *TINY, *data, f"output={tmp_path / 'run'}",
           f"mlflow.tracking_uri=sqlite:///{tmp_path / 'm.db'}"]  # fmt: skip
    result = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["final_step"] == 4


@pytest.mark.slow  # waits out the bound (~1 min)
def test_workers_that_cannot_start_are_an_error_within_a_bounded_time(data, tmp_path):
    """The old behaviour forced back on (Ray's uv integration): the workers die on start, and instead of
    waiting for them without end the training stops with the fix."""
    uv = shutil.which("uv")
    env = {k: v for k, v in os.environ.items() if k != "UV_PROJECT_ENVIRONMENT"}
    env.update(RAY_ENABLE_UV_RUN_RUNTIME_ENV="1", ACOT_WORKER_START_TIMEOUT_S="45")
    cmd = [uv, "run", "--frozen", "--no-sync", "acot", "train", *TINY, *data, f"output={tmp_path / 'run'}",
           f"mlflow.tracking_uri=sqlite:///{tmp_path / 'm.db'}"]  # fmt: skip
    start = time.time()
    result = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert result.returncode != 0 and "no Ray worker started within 45 s" in result.stderr
    assert time.time() - start < 240


def test_a_missing_or_wrong_auth_token_says_where_the_token_goes(head, tmp_path):
    token = (Path.home() / ".ray" / "auth_token").read_text().strip()
    base = {k: v for k, v in os.environ.items() if not k.startswith("RAY_AUTH_TOKEN")}
    missing = subprocess.run([sys.executable, "-m", "pipelines.cli", "jobs", "--address", head], cwd=ROOT,
                             env={**base, "HOME": str(tmp_path)}, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert missing.returncode == 2 and "~/.ray/auth_token" in missing.stderr, missing.stderr[-2000:]
    wrong = subprocess.run([sys.executable, "-m", "pipelines.cli", "jobs", "--address", head], cwd=ROOT,
                           env={**base, "RAY_AUTH_TOKEN": "0" * len(token)}, capture_output=True, text=True,
                           timeout=120)  # fmt: skip
    assert wrong.returncode == 2 and "auth token" in wrong.stderr, wrong.stderr[-2000:]
    for result in (missing, wrong):
        assert token not in result.stdout + result.stderr


@pytest.mark.slow  # a MuJoCo environment on the cluster (~1 min)
def test_submit_a_rollout_that_logs_to_the_tracking_server(head, mlflow_server, tmp_path):
    out = tmp_path / "random.json"
    result = _acot("submit", "--address", head, "--", "rollout", "benchmark=sim_lift", "rollout.method=random",
                   "rollout.episodes=1", "rollout.workers=1", f"rollout.dir={tmp_path / 'rollout'}", f"output={out}",
                   f"mlflow.tracking_uri={mlflow_server}")  # fmt: skip
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-2000:]
    rate = json.loads(out.read_text())["success_rate"]
    import mlflow

    mlflow.set_tracking_uri(mlflow_server)
    runs = mlflow.search_runs(experiment_names=["acot/sim_lift"], filter_string="tags.stage = 'rollout'")
    assert len(runs) == 1 and runs.iloc[0]["metrics.success_rate"] == pytest.approx(rate)
    assert runs.iloc[0]["status"] == "FINISHED"


@pytest.mark.slow
def test_ctrl_c_without_a_terminal_stops_the_job(head, data, tmp_path):
    import signal

    env = {**os.environ, "PATH": f"{VENV_BIN}:{os.environ['PATH']}"}
    cmd = [sys.executable, "-m", "pipelines.cli", "submit", "--address", head, "--", "train", *TINY, *data,
           "train.steps=100000", f"output={tmp_path / 'run'}", f"mlflow.tracking_uri=sqlite:///{tmp_path / 'm.db'}"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.time() + 240
    while not (tmp_path / "run" / "history.jsonl").is_file():  # the job is training
        assert proc.poll() is None and time.time() < deadline, proc.communicate()[1][-3000:]
        time.sleep(1)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "stopping acot-train-" in err and "STOPPED" in err, err[-2000:]
