"""`acot sweep` end to end on the tiny preset: a real study on a private local Ray, logging to a real `mlflow
server` on loopback. One grid of five points gives every trial state (a completed trial, an invalid
combination, a trial the median pruner stops from rank 0, a trial that fails, a second completed one); the
sweep is killed (SIGKILL) during the last and run again: the study resumes it from its checkpoints, and no
trial is lost or counted twice. Then the report, best.yaml fed back into `acot train`, MLflow's parent and
child runs through `mlflow.search_runs`, and optuna-dashboard serving the study over HTTP."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import optuna
import pytest
import yaml
from optuna.trial import TrialState

from tests.conftest import free_port, wait_http

# Six trainings and two sweep runs (~4 min on 2 cores): -m slow. CI runs the smoke study instead, submitted
# to a real Ray head (tests/cluster/test_submit.py::test_submit_a_sweep: COMPLETE, PRUNED, invalid, MLflow).
pytestmark = [pytest.mark.timeout(900), pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
# The tiny dataset of tests/train/conftest.py as plain overrides (as tests/train/test_init.py).
BASE = [
    "recipe=sim_plain",
    "model=tiny",
    "model.max_token_len=48",
    "benchmark.spec.chunk.action_horizon=6",
    "benchmark.spec.chunk.ref_horizon=4",
    "train.steps=8",
    "train.global_batch_size=2",
    "train.eval_every=2",
    "train.log_every=1",
    "train.checkpoint.every=2",
    "train.optim.warmup_steps=0",
    "train.data.loader_workers=0",
    "train.data.val_fraction=0.25",
    "train.data.val_samples=2",
    "ray.num_workers=1",
    "ray.max_failures=0",
    "mlflow.system_metrics=null",
]
POINT = {
    "train.optim.lr": 3.0e-3,
    "model.iar.projector_group_size": 1,
    "train.fail_at_step": None,
    "train.seed": 0,
}
POINTS = [
    POINT,  # 0: COMPLETE
    {**POINT, "model.iar.projector_group_size": 2},  # 1: invalid (2 does not divide the tiny depth 3)
    {**POINT, "train.optim.lr": 0.3},  # 2: its val/loss at step 2 is far above trial 0's: PRUNED
    {**POINT, "train.fail_at_step": 3},  # 3: raises at step 3 with no restarts left: FAIL
    {**POINT, "train.seed": 1},  # 4: killed mid-run with the sweep, resumed by the rerun as trial 5
]
SPACE = {
    "defaults": ["schema", "_self_"],
    "sampler": "grid",
    "params": {
        "train.optim.lr": {"choices": [3.0e-3, 0.3]},
        "model.iar.projector_group_size": {"choices": [1, 2]},
        "train.fail_at_step": {"choices": [None, 3]},
        "train.seed": {"choices": [0, 1]},
    },
    "points": POINTS,
    "objectives": [{"metric": "val/loss", "direction": "minimize"}],
    "evaluate": "none",
    "pruner": {"kind": "median", "metric": "val/loss", "direction": "minimize", "n_startup_trials": 1},
}


@pytest.fixture(scope="module")
def project(tmp_path_factory, mlflow_server):
    """The generated dataset, its statistics and a config tree with the test space -> base, env, inputs."""
    from acot.configs import from_dict
    from acot.data.spec import DatasetSpec
    from acot.data.stats import compute_stats, lerobot_episode_source, save_stats
    from tests.data.lerobot_fixtures import make_lerobot_dataset
    from tests.train.conftest import SPEC

    base = tmp_path_factory.mktemp("sweep")
    env = {
        **os.environ,
        "HF_LEROBOT_HOME": str(base / "hf"),
        "RAY_USAGE_STATS_ENABLED": "0",
        "ACOT_CONFIG_DIR": str(base / "configs"),
    }
    os.environ.setdefault("HF_LEROBOT_HOME", env["HF_LEROBOT_HOME"])
    spec = from_dict(DatasetSpec, SPEC)
    data = make_lerobot_dataset(base / "lerobot", spec, num_episodes=4, length=30)
    save_stats(compute_stats(lerobot_episode_source(data, spec.chunk)), base / "stats.json")
    shutil.copytree(ROOT / "configs", base / "configs")
    (base / "configs" / "sweep" / "states.yaml").write_text(yaml.safe_dump(SPACE, sort_keys=False))
    inputs = [f"dataset={data}", f"stats={base / 'stats.json'}", f"mlflow.tracking_uri={mlflow_server}"]
    return base, env, inputs


@pytest.fixture(scope="module")
def study(project, mlflow_server):
    """Run the sweep, kill it during the last trial, run it again. -> what the tests inspect."""
    base, env, inputs = project
    command = [
        sys.executable, "-m", "pipelines.cli", "sweep", "sweep=states", *BASE, *inputs,
        f"sweep.dir={base / 'sweeps'}", f"sweep.archive={base / 'archive'}",
    ]  # fmt: skip
    study_dir = base / "sweeps" / "sim-states"
    killed = study_dir / "trial_4" / "run" / "checkpoints"

    with (base / "first.log").open("w") as log:
        first = subprocess.Popen(
            command, cwd=base, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
        )
        deadline = time.time() + 480
        while not (killed.is_dir() and any(not p.name.endswith(".tmp") for p in killed.iterdir())):
            assert first.poll() is None, (base / "first.log").read_text()[-3000:]
            assert time.time() < deadline, "the last trial never wrote a checkpoint"
            time.sleep(0.5)
        os.killpg(first.pid, signal.SIGKILL)
        first.wait(timeout=30)
    _wait_for_orphans(killed.parent)
    second = subprocess.run(command, cwd=base, env=env, capture_output=True, text=True, timeout=480)
    assert second.returncode == 0, second.stdout[-3000:] + second.stderr[-3000:]
    storage = optuna.storages.JournalStorage(
        optuna.storages.journal.JournalFileBackend(str(study_dir / "study.journal"))
    )
    loaded = optuna.load_study(study_name="sim-states", storage=storage)
    return {"dir": study_dir, "study": loaded, "uri": mlflow_server, "base": base, "env": env, "inputs": inputs,
            "log": second.stderr}  # fmt: skip


def _wait_for_orphans(run_dir: Path, quiet_s: float = 3.0, timeout_s: float = 60.0) -> None:
    """After a SIGKILL, Ray's workers exit when they notice their raylet is gone: wait until the killed
    trial's run directory stops changing, so the rerun is the only writer."""

    def state():
        return sorted((p.name, p.stat().st_mtime_ns) for p in run_dir.rglob("*") if p.is_file())

    last, since, deadline = state(), time.time(), time.time() + timeout_s
    while time.time() < deadline and time.time() - since < quiet_s:
        time.sleep(0.5)
        now = state()
        if now != last:
            last, since = now, time.time()


def _state(trial) -> str:
    reason = str(trial.user_attrs.get("fail_reason", ""))
    return trial.state.name + (
        f" {reason.split(':')[0]}" if reason.startswith(("invalid", "interrupted")) else ""
    )


def test_every_trial_state_and_the_resumed_trial(study):
    trials = sorted(study["study"].trials, key=lambda t: t.number)
    states = [_state(t) for t in trials]
    assert states == ["COMPLETE", "FAIL invalid", "PRUNED", "FAIL", "FAIL interrupted", "COMPLETE"], states
    assert "InjectedFault" in trials[3].user_attrs["fail_reason"]
    assert "must divide llm.depth" in trials[1].user_attrs["fail_reason"]
    assert trials[2].user_attrs["pruned_at_step"] == 2 and list(trials[2].intermediate_values) == [2]
    # the rerun's attempt of the killed trial: same params, same directory, resumed from its checkpoints
    resumed = trials[5]
    assert resumed.params == trials[4].params and resumed.user_attrs["root"] == 4
    assert resumed.user_attrs["attempt"] == 2
    metrics = json.loads((study["dir"] / "trial_4" / "run" / "metrics.json").read_text())
    assert metrics["final_step"] == 8 and metrics["resumes"] >= 1
    # each grid point is held by exactly one chain whose last attempt is finished: none lost, none doubled
    chains = {}
    for t in trials:
        chains.setdefault(t.user_attrs["root"], []).append(t)
    assert sorted(chains) == [0, 1, 2, 3, 4]
    finals = [chain[-1] for chain in chains.values()]
    assert all(t.state.is_finished() for t in finals)
    assert sorted(json.dumps(t.params, sort_keys=True) for t in finals) == sorted(
        json.dumps(p, sort_keys=True) for p in POINTS
    )
    assert not (study["dir"] / "trial_1").exists()  # the invalid combination never started


def test_the_archive_holds_the_records_and_the_study(study):
    """sweep.archive: the journal, report and per-trial summaries copied after every trial; no policies."""
    archive = study["base"] / "archive" / "sim-states"
    for record in ("study.journal", "report/summary.md", "trial_0/run/metrics.json"):
        assert (archive / record).read_bytes() == (study["dir"] / record).read_bytes(), record
    for trial in (0, 2, 3, 4):  # the invalid trial 1 never started; 5 resumed in 4's directory
        assert (archive / f"trial_{trial}" / "run" / "config.yaml").is_file(), trial
    assert {p.parent.name for p in archive.glob("trial_*/trial.json")} == {"trial_0", "trial_2", "trial_4"}
    assert json.loads((archive / "trial_4" / "run" / "metrics.json").read_text())["final_step"] == 8
    kept = {p.name for p in archive.rglob("*") if p.is_file()}
    assert not {"model.safetensors", "trial.log"} & kept and not any(".tmp" in name for name in kept)
    log = (archive / "sweep.log").read_text()  # both runs of the command, the kill between them
    assert log.count("study sim-states (grid)") == 2 and "trial 5 (" in log
    assert "trained 8 steps" in (study["dir"] / "trial_0" / "trial.log").read_text()  # each trial's own log
    journal = optuna.storages.journal.JournalFileBackend(str(archive / "study.journal"))
    copy = optuna.load_study(study_name="sim-states", storage=optuna.storages.JournalStorage(journal))
    assert [t.state for t in copy.trials] == [t.state for t in study["study"].trials]


def test_report_and_best_yaml_train_again(study, tmp_path):
    report = study["dir"] / "report"
    summary = (report / "summary.md").read_text()
    assert "2 complete, 1 pruned, 1 failed, 1 invalid, 0 interrupted" in summary
    assert summary.count("\n| ") == 7  # header + 6 trials
    for plot in ("history", "intermediate", "parallel_coordinate", "slice", "importances"):
        assert (report / f"{plot}.png").stat().st_size > 1000, plot
    best = study["study"].best_trial
    assert best.number in (0, 5)
    config = yaml.safe_load((report / "best.yaml").read_text())
    assert config["train.seed"] == best.params["train.seed"] and config["recipe"] == "sim_plain"
    assert config["train.steps"] == 8 and "dataset" not in config

    from pipelines.cli import main as acot

    out = tmp_path / "again"
    args = [f"@{report / 'best.yaml'}", *study["inputs"], f"output={out}"]
    assert acot(["train", *args]) == 0
    rows = [json.loads(line) for line in (out / "history.jsonl").read_text().splitlines()]
    final = [r["val/loss"] for r in rows if "val/loss" in r][-1]
    assert final == pytest.approx(best.value, rel=1e-6)


def test_mlflow_parent_and_children(study):
    import mlflow

    mlflow.set_tracking_uri(study["uri"])
    runs = mlflow.search_runs(
        experiment_names=["acot/sim"], filter_string="tags.`optuna.study` = 'sim-states'"
    )
    parents = runs[runs["tags.stage"] == "sweep"]
    assert len(parents) == 1 and parents.iloc[0]["status"] == "FINISHED"
    parent = parents.iloc[0]
    assert parent["metrics.trials/complete"] == 2 and parent["metrics.trials/pruned"] == 1
    children = runs[runs["tags.mlflow.parentRunId"] == parent["run_id"]].set_index("tags.optuna.trial")
    assert sorted(children.index, key=int) == [str(n) for n in range(6)]
    expected = {"0": "FINISHED", "1": "FAILED", "2": "KILLED", "3": "FAILED", "4": "KILLED", "5": "FINISHED"}
    assert children["status"].to_dict() == expected
    assert children.loc["2", "params.train.optim.lr"] == "0.3"
    assert children.loc["2", "metrics.intermediate/val/loss"] > children.loc["0", "metrics.val/loss"]
    assert children.loc["5", "metrics.val/loss"] == pytest.approx(study["study"].trials[5].value)
    # the trial's training run is nested under its child run
    for n in ("0", "5"):
        training = mlflow.get_run(children.loc[n, "tags.training_run_id"])
        assert training.data.tags["mlflow.parentRunId"] == children.loc[n, "run_id"]
        assert training.info.status == "FINISHED"


def test_optuna_dashboard_reads_the_study(study):
    port = free_port()
    journal = study["dir"] / "study.journal"
    proc = subprocess.Popen(
        [
            str(Path(sys.executable).parent / "optuna-dashboard"),
            str(journal),
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        url = f"http://127.0.0.1:{port}"
        wait_http(url + "/api/studies", proc, "optuna-dashboard", timeout_s=60)
        summaries = json.load(urllib.request.urlopen(url + "/api/studies", timeout=10))["study_summaries"]
        assert [s["study_name"] for s in summaries] == ["sim-states"]
        detail = json.load(
            urllib.request.urlopen(f"{url}/api/studies/{summaries[0]['study_id']}", timeout=10)
        )
        assert len(detail["trials"]) == 6
        assert sorted(t["state"] for t in detail["trials"]).count("Complete") == 2
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_a_second_driver_of_the_same_study_is_refused(study):
    from acot.sweep.study import driver_lock

    refused = pytest.raises(ValueError, match="another acot sweep drives this study")
    with driver_lock(study["dir"]), refused, driver_lock(study["dir"]):
        pass


# a second study (~1.5 min); the RDB bookkeeping itself runs in CI (tests/sweep/test_config.py)
def test_a_study_on_postgresql(project, postgres):
    """The cluster setup: the study in PostgreSQL, trials' intermediate values written by their training's rank 0
    from Ray workers; the first three points end COMPLETE, FAIL (invalid) and PRUNED as on the journal."""
    base, env, inputs = project
    url = postgres("sweep")
    command = [
        sys.executable, "-m", "pipelines.cli", "sweep", "sweep=states", *BASE, *inputs,
        f"sweep.dir={base / 'sweeps_pg'}", "sweep.n_trials=3", f"sweep.storage='{url}'",  # quoted: it has ?host=
    ]  # fmt: skip
    done = subprocess.run(command, cwd=base, env=env, capture_output=True, text=True, timeout=480)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    trials = optuna.load_study(study_name="sim-states", storage=url).trials
    seen = [(t.number, t.state.name, t.user_attrs.get("fail_reason")) for t in trials]
    assert [t.state for t in trials] == [TrialState.COMPLETE, TrialState.FAIL, TrialState.PRUNED], seen
    assert trials[1].user_attrs["fail_reason"].startswith("invalid:")
    assert trials[2].intermediate_values  # reported by the trial's training, in another process
    assert not (base / "sweeps_pg" / "sim-states" / "study.journal").exists()
