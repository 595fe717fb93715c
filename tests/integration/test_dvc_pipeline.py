"""End-to-end smoke run of the whole DVC pipeline (collect -> convert -> validate -> stats -> ...) on Lift.

Runs the real `dvc repro` in a scratch git checkout of the project's dvc.yaml/params.yaml/configs, then checks
what a user would: the dataset loads with lerobot, the QA report passed and drew its PNGs, the statistics are
there, and an unchanged rerun does nothing.
"""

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
    params["benchmark"] = "sim_lift"
    params["collect"].update(episodes_per_task=2, workers=1)
    params["convert"]["workers"] = 1
    # Smoke sizes for the later stages: a few optimiser steps of the tiny model on one Ray worker.
    params["recipe"] = "smoke"
    params["ray"]["num_workers"] = 1
    if "rollout" in params:
        params["rollout"].update(episodes=1, workers=1)
    (work / "params.yaml").write_text(yaml.safe_dump(params))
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
    _run(["git", "init", "-q"], work, env)
    _run(["dvc", "init", "-q"], work, env)
    start = time.perf_counter()
    log = _run(["dvc", "repro"], work, env)
    return work, env, log, time.perf_counter() - start


def test_pipeline_outputs(project):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    work, _, log, seconds = project
    print(f"dvc repro (smoke) took {seconds:.0f}s")
    collect = json.loads((work / "metrics/collect.json").read_text())
    assert collect["tasks"]["lift"]["successes"] == 2
    ds = LeRobotDataset("local/sim_lift", root=work / "data/lerobot/sim_lift")
    assert ds.num_episodes == 2 and ds.fps == 20
    item = ds[0]
    assert item["observation.images.front"].shape == (3, 64, 64)
    assert item["task"] == "lift the red cube"
    qa = json.loads((work / "reports/qa/sim_lift/qa.json").read_text())
    assert qa["ok"] and qa["num_episodes"] == 2
    assert len(list((work / "reports/qa/sim_lift/visual").glob("*.png"))) >= 2
    stats = json.loads((work / "data/stats/sim_lift.json").read_text())
    assert stats["actions"]["count"] == len(ds)
    assert set(stats) >= {"state", "actions", "coarse_actions"}


def test_unchanged_rerun_does_nothing(project):
    work, env, _, _ = project
    start = time.perf_counter()
    log = _run(["dvc", "repro"], work, env)
    assert time.perf_counter() - start < 30
    stages = yaml.safe_load((work / "dvc.yaml").read_text())["stages"]
    for stage in stages:
        assert f"Stage '{stage}' didn't change, skipping" in log
