"""End-to-end smoke run of the whole DVC pipeline (collect -> ... -> train -> rollout -> report) on Lift, with
two external benchmarks: a real-robot dataset that is there (validate -> ... -> openloop -> report) and a LIBERO
entry whose data and simulator are not (skipped, with placeholders and a report saying why).

Runs the real `dvc repro` in a scratch git checkout of the project's dvc.yaml/params.yaml/configs (the `smoke`
recipe: a few steps of the tiny model), then checks what a user would: the dataset loads with lerobot, the QA
report passed and drew its PNGs, the statistics are there, the report's numbers are the stages' own, `dvc
plots show` renders, an unchanged rerun does nothing, an edited param reruns only what depends on it, and a
queued grid of two DVC experiments runs and is listed with its success rate beside its params.
"""

import csv
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
VENV_BIN = Path(sys.executable).parent
B = "sim_lift"
REAL, ABSENT = "agibot_g1", "libero"  # external benchmarks: one with its data, one without
REAL_OVERRIDES = (  # the plain ACoT model at the tiny preset on 32 px cameras (the robot's shape otherwise)
    "model.preset=tiny train.steps=4 train.global_batch_size=4 'benchmark.spec.image_size=[32,32]' "
    "openloop.stride=10 mlflow.system_metrics=null"
)


def _run(cmd, cwd, env):
    proc = subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    return proc.stdout + proc.stderr


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    work = tmp_path_factory.mktemp("project")
    for name in ("acot", "pipelines", "configs"):
        shutil.copytree(ROOT / name, work / name, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "dvc.yaml", work / "dvc.yaml")
    shutil.copy(ROOT / ".dvcignore", work / ".dvcignore")
    params = yaml.safe_load((ROOT / "params.yaml").read_text())
    params["benchmarks"] = {B: {"recipe": "smoke"}}  # a few optimiser steps of the tiny model
    params["collect"].update(episodes_per_task=2, workers=1)
    params["convert"]["workers"] = 1
    params["ray"]["num_workers"] = 1
    params["rollout"].update(episodes=1, reference_episodes=1, workers=1)
    # relative dataset paths: `dvc exp run --queue` copies of the project lack them, so there it is skipped
    params["external"] = {
        REAL: {"recipe": "sim_plain", "dataset": f"data/lerobot/{REAL}", "eval": "openloop", "overrides": REAL_OVERRIDES},
        ABSENT: {"recipe": "libero", "dataset": f"data/lerobot/{ABSENT}", "eval": "rollout", "overrides": ""},
    }  # fmt: skip
    (work / "params.yaml").write_text(yaml.safe_dump(params))
    _real_robot_dataset(work / "data" / "lerobot" / REAL)
    (work / ".gitignore").write_text(f"/data/lerobot/{REAL}/\n")  # brought by the user, not versioned
    env = dict(
        os.environ,
        PATH=f"{VENV_BIN}{os.pathsep}{os.environ['PATH']}",
        ACOT_CONFIG_DIR=str(work / "configs"),
        HF_LEROBOT_HOME=str(work / ".hf"),
        MLFLOW_TRACKING_URI=f"sqlite:///{work / 'mlflow.db'}",  # never the project's own database
        DVC_NO_ANALYTICS="1",
        GIT_AUTHOR_NAME="t",
        GIT_AUTHOR_EMAIL="t@t",
        GIT_COMMITTER_NAME="t",
        GIT_COMMITTER_EMAIL="t@t",
    )
    env.pop("ACOT_LIBERO_PYTHON", None)  # LIBERO is absent here, whatever this machine has
    _run(["git", "init", "-q"], work, env)
    _run(["dvc", "init", "-q"], work, env)
    start = time.perf_counter()
    log = _run(["dvc", "repro"], work, env)
    seconds = time.perf_counter() - start
    _run(["git", "add", "-A"], work, env)  # `dvc exp` needs a commit to start from
    _run(["git", "commit", "-qm", "smoke"], work, env)
    return work, env, log, seconds


def _start_queue(work: Path, env: dict) -> None:
    """`dvc queue start` returns once its worker is up; the worker lives on, so its output goes to a file
    (through a pipe, waiting for `dvc queue start` would wait for the worker)."""
    with (work / "queue-start.log").open("a") as log:
        done = subprocess.run(["dvc", "queue", "start", "-j", "1"], cwd=work, env=env, stdout=log,
                              stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, timeout=120)  # fmt: skip
    assert done.returncode == 0, (work / "queue-start.log").read_text()[-3000:]


def _real_robot_dataset(root: Path) -> None:
    from pipelines.cli import compose
    from pipelines.common import dataset_spec
    from tests.data.lerobot_fixtures import make_lerobot_dataset

    spec = dataset_spec(compose([f"benchmark={REAL}", "benchmark.spec.image_size=[32,32]"]))
    make_lerobot_dataset(root, spec, num_episodes=4, length=36)


def _json(work: Path, path: str) -> dict:
    return json.loads((work / path).read_text())


def test_pipeline_outputs(project):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    work, _, log, seconds = project
    print(f"dvc repro (smoke) took {seconds:.0f}s")
    collect = _json(work, f"metrics/{B}/collect.json")
    assert collect["tasks"]["lift"]["successes"] == 2
    ds = LeRobotDataset(f"local/{B}", root=work / f"data/lerobot/{B}")
    assert ds.num_episodes == 2 and ds.fps == 20
    item = ds[0]
    assert item["observation.images.front"].shape == (3, 64, 64)
    assert item["task"] == "lift the red cube"
    qa = _json(work, f"reports/qa/{B}/qa.json")
    assert qa["ok"] and qa["num_episodes"] == 2
    assert len(list((work / f"reports/qa/{B}/visual").glob("*.png"))) >= 2
    stats = _json(work, f"data/stats/{B}.json")
    assert stats["actions"]["count"] == len(ds)
    assert set(stats) >= {"state", "actions", "coarse_actions", "env_state"}
    train = _json(work, f"metrics/{B}/train.json")
    assert train["final_step"] == 4 and (work / f"runs/{B}/policy/model.safetensors").is_file()
    rollout = _json(work, f"metrics/{B}/rollout.json")
    assert rollout["episodes"] == 1 and rollout["method"] == "policy"


def test_report_holds_the_stages_numbers(project):
    work, *_ = project
    summary = _json(work, f"metrics/{B}/summary.json")
    qa, train = _json(work, f"reports/qa/{B}/qa.json"), _json(work, f"metrics/{B}/train.json")
    rollout = _json(work, f"metrics/{B}/rollout.json")
    assert (summary["benchmark"], summary["recipe"]) == (B, "smoke")
    assert (
        summary["dataset"]["episodes"] == qa["num_episodes"]
        and summary["dataset"]["frames"] == qa["num_frames"]
    )
    assert summary["dataset"]["qa_errors"] == qa["num_errors"] == 0
    assert summary["training"]["final_step"] == train["final_step"]
    assert (
        summary["training"]["loss"] == train["loss"]
        and summary["training"]["wall_seconds"] == train["wall_seconds"]
    )
    evaluation = summary["evaluation"]
    assert evaluation["success_rate"] == rollout["success_rate"]
    assert evaluation["success_ci95"] == rollout["success_ci95"]
    assert evaluation["per_task"]["lift"]["successes"] == rollout["per_task"]["lift"]["successes"]
    for name in ("expert", "random"):
        reference = _json(work, f"metrics/{B}/rollout_{name}.json")
        assert summary["references"][name]["success_rate"] == reference["success_rate"]
        assert reference["method"] == name
    assert summary["references"]["expert"]["success_rate"] == 1.0  # the scripted expert lifts
    assert len(summary["git_commit"]) >= 7 and len(summary["dvc_lock_sha256"]) == 64
    report = (work / f"reports/{B}/report.md").read_text()
    assert f"{train['final_step']} steps" in report and "| expert |" in report and "| random |" in report
    assert (
        "![training curves](loss_curves.png)" in report and (work / f"reports/{B}/loss_curves.png").is_file()
    )
    assert "<table>" in (work / f"reports/{B}/report.html").read_text()  # the same page as HTML
    curve = (work / f"metrics/plots/train_curve/{B}.csv").read_text().splitlines()
    history = [json.loads(line) for line in (work / f"runs/{B}/history.jsonl").read_text().splitlines()]
    logged = sorted({row["step"] for row in history if "loss" in row or "val/loss" in row})
    assert curve[0].startswith("step,loss") and [int(row.split(",")[0]) for row in curve[1:]] == logged
    assert logged[-1] == train["final_step"]
    assert (work / f"metrics/plots/success/{B}.csv").read_text().splitlines()[1].startswith("lift,")


def test_an_external_benchmark_with_its_data_runs_open_loop(project):
    work, *_ = project
    assert _json(work, f"metrics/{REAL}/check.json")["available"] is True
    train, scores = _json(work, f"metrics/{REAL}/train.json"), _json(work, f"metrics/{REAL}/openloop.json")
    assert train["final_step"] == 4 and (work / f"runs/{REAL}/policy/model.safetensors").is_file()
    summary = _json(work, f"metrics/{REAL}/summary.json")
    assert summary["skipped"] is None and summary["openloop"]["mse"] == scores["mse"]
    assert summary["dataset"]["episodes"] == 4 and summary["training"]["final_step"] == 4
    report = (work / f"reports/{REAL}/report.md").read_text()
    assert f"chunk MSE {scores['mse']:.4g}" in report


def test_an_external_benchmark_without_its_data_is_skipped_saying_why(project):
    work, env, log, _ = project
    check = _json(work, f"metrics/{ABSENT}/check.json")
    assert check["available"] is False
    assert any("does not exist" in m for m in check["missing"])  # the dataset
    assert any("libero is not importable" in m for m in check["missing"])  # the simulator's venv
    assert f"acot train: {ABSENT} skipped: dataset" in log  # said while `dvc repro` went on
    assert (work / f"runs/{ABSENT}/policy/SKIPPED.json").is_file()
    assert _json(work, f"metrics/{ABSENT}/train.json")["skipped"] is True
    summary = _json(work, f"metrics/{ABSENT}/summary.json")
    assert summary["skipped"] == check["missing"] and summary["training"] is None
    assert "**Skipped**" in (work / f"reports/{ABSENT}/report.md").read_text()
    # a placeholder is never taken for a policy
    out = subprocess.run(
        ["acot", "rollout", f"benchmark={ABSENT}", f"policy=runs/{ABSENT}/policy", "output=x.json"],
        cwd=work, env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 2 and "placeholder of a skipped DVC stage" in out.stderr


def test_plots_render(project, tmp_path):
    work, env, _, _ = project
    _run(["dvc", "plots", "show", "--out", str(tmp_path / "plots")], work, env)
    html = (tmp_path / "plots" / "index.html").read_text()
    for name in (B, REAL, ABSENT):  # dvc.yaml's top-level plots: a chart per benchmark file
        assert f"metrics_plots_train_curve_{name}_csv" in html and f"metrics_plots_success_{name}_csv" in html
    assert '"step": "4"' in html  # the curve's data (its last logged step) are in the page


def test_unchanged_rerun_does_nothing(project):
    work, env, _, _ = project
    start = time.perf_counter()
    log = _run(["dvc", "repro"], work, env)
    # dvc's own start plus the two `acot check` runs of ext_check: seconds. The skips asserted below are the
    # real check; the bound catches work done outside a stage (a slow import, a hash of the data), and leaves
    # room for a loaded 2-core machine.
    assert time.perf_counter() - start < 15
    for stage in yaml.safe_load((work / "dvc.yaml").read_text())["stages"]:
        if not stage.startswith("ext_"):
            assert f"Stage '{stage}@{B}' didn't change, skipping" in log
        elif stage != "ext_check":  # the check runs every time (data may have appeared), its verdict did not change
            for name in (REAL, ABSENT):
                assert f"Stage '{stage}@{name}' didn't change, skipping" in log


def test_an_edited_param_reruns_only_the_stages_that_depend_on_it(project):
    work, env, _, _ = project
    params = yaml.safe_load((work / "params.yaml").read_text())
    params["rollout"]["episodes"] = 2
    (work / "params.yaml").write_text(yaml.safe_dump(params))
    log = _run(["dvc", "repro"], work, env)
    assert f"Running stage 'rollout@{B}'" in log and f"Running stage 'report@{B}'" in log
    for stage in ("collect", "convert", "validate", "stats", "train", "reference"):
        assert f"Stage '{stage}@{B}' didn't change, skipping" in log
    assert _json(work, f"metrics/{B}/rollout.json")["episodes"] == 2
    assert _json(work, f"metrics/{B}/summary.json")["evaluation"]["episodes"] == 2
    _run(["git", "commit", "-qam", "two rollout episodes"], work, env)


@pytest.mark.slow  # two more pipeline runs through DVC's queue (~4 min)
def test_a_queued_grid_of_experiments_runs_and_compares(project):
    work, env, _, _ = project
    grid = {"seed1": ["train.seed=1"], "steps6": ["train.steps=6", "model.variant=iar"]}
    for name, sets in grid.items():
        _run(["dvc", "exp", "run", "--queue", *(a for s in sets for a in ("-S", s)), "-n", name], work, env)
    _start_queue(work, env)
    deadline = time.time() + 900
    while True:
        status = _run(["dvc", "queue", "status"], work, env)
        if "Queued" not in status and "Running" not in status:
            break
        assert time.time() < deadline, status
        if "Running" not in status and "0 active" in status:
            # DVC's worker can exit between two tasks, leaving the next one queued: start one again
            _start_queue(work, env)
        time.sleep(5)
    subprocess.run(["dvc", "queue", "stop"], cwd=work, env=env, capture_output=True, timeout=120)  # idle workers
    assert status.count("Success") == 2, status
    table = _run(["dvc", "exp", "show", "--csv"], work, env)
    header, *rows = list(csv.reader(table.strip().splitlines()))  # quoted cells hold commas (QA findings)
    rows = {row[0]: dict(zip(header, row)) for row in rows if row[0] in grid}
    assert set(rows) == set(grid)
    assert rows["seed1"]["train.seed"] == "1" and rows["steps6"]["train.steps"] == "6"
    assert rows["steps6"]["model.variant"] == "iar"
    success = [c for c in header if c.endswith("evaluation.success_rate")]
    steps = [c for c in header if c.endswith("training.final_step")]
    assert success and all(row[success[0]] != "" for row in rows.values())
    assert steps and rows["steps6"][steps[0]] == "6"  # the -S value reached the training
