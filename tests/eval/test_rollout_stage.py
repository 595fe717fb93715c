"""`acot rollout` end to end on the real sim suite: a saved tiny policy, robosuite Lift, metrics + videos + MLflow."""

from __future__ import annotations

import dataclasses
import json
import socket

import pytest
import torch

from acot.model.policy import ACoTPolicy
from acot.model.presets import tiny
from acot.model.weights import save_policy
from pipelines.cli import compose, main
from pipelines.common import weights_digest
from pipelines.serve import build_server


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory):
    torch.manual_seed(0)
    # The sim benchmark: 7-D delta EEF actions, 9-D state; 64 px images are resized to the model's 32.
    cfg = dataclasses.replace(tiny(), action_dim=7, state_dim=9, action_horizon=10, ref_horizon=15)
    unit = lambda d: {"mean": [0.0] * d, "std": [1.0] * d}  # noqa: E731
    stats = {"state": unit(9), "actions": unit(7), "coarse_actions": unit(7)}
    return save_policy(tmp_path_factory.mktemp("run") / "policy", ACoTPolicy(cfg), cfg, stats)


def test_rollout_stage_on_lift(policy_dir, tmp_path, capsys):
    out, run_dir = tmp_path / "metrics" / "rollout.json", tmp_path / "rollout"
    args = [
        "rollout",
        "benchmark=sim_lift",
        f"policy={policy_dir}",
        f"output={out}",
        f"rollout.dir={run_dir}",
        "rollout.episodes=2",
        "rollout.workers=0",
        "rollout.videos_per_task=1",
        "rollout.progress=false",
        "+rollout.env.max_steps.lift=12",
        "serve.inference.action_steps=2",
        "serve.inference.ear_steps=2",
        f"mlflow.tracking_uri=sqlite:///{tmp_path / 'mlflow.db'}",
    ]
    assert main(args) == 0
    m = json.loads(out.read_text())
    assert m["episodes"] == 2 and m["per_task"]["lift"]["max_steps"] == 12
    assert m["mean_episode_length"] == 12 and m["success_rate"] == 0.0  # an untrained policy in 12 steps
    assert m["policy_latency_ms"]["n"] == 2 * 3  # ceil(12 / replan 5) chunks per episode
    assert 0 <= m["clamped_chunk_fraction"] <= 1
    assert (run_dir / "videos" / "lift" / "0000.mp4").stat().st_size > 0
    assert not (run_dir / "videos" / "lift" / "0001.mp4").exists()
    assert (run_dir / "success.png").exists() and len(list(run_dir.glob("episodes-*/mlflow_run.json"))) == 1
    # The same command again resumes: nothing left to run, identical metrics.
    assert main(args) == 0
    again = json.loads(out.read_text())
    assert again["per_task"] == m["per_task"]
    [log] = run_dir.glob("episodes-*.jsonl")
    lines = log.read_text().splitlines()
    assert len(lines) == 1 + 2 and json.loads(lines[0])["header"]["policy"]["sha256"]


def test_rollout_stage_through_acot_serve_matches_the_in_process_run(policy_dir, tmp_path, capsys):
    """The deployed server, evaluated closed loop: the same episodes as the in-process policy (batch 1), and a
    log keyed to the served weights."""
    flow = ["serve.inference.action_steps=2", "serve.inference.ear_steps=2"]
    common = [
        "rollout",
        "benchmark=sim_lift",
        "rollout.episodes=2",
        "rollout.workers=0",
        "rollout.progress=false",
    ]
    common += ["rollout.videos_per_task=0", "+rollout.env.max_steps.lift=12", *flow]
    common += [f"mlflow.tracking_uri=sqlite:///{tmp_path / 'mlflow.db'}"]
    local = [*common, f"policy={policy_dir}", "rollout.policy_batch=1"]
    assert main([*local, f"output={tmp_path / 'local.json'}", f"rollout.dir={tmp_path / 'local'}"]) == 0
    server = build_server(compose(["benchmark=sim_lift", f"policy={policy_dir}", "serve.port=0", *flow]))
    with server.start():
        remote = [*common, "rollout.method=server", f"rollout.server=ws://127.0.0.1:{server.port}"]
        assert (
            main([*remote, f"output={tmp_path / 'served.json'}", f"rollout.dir={tmp_path / 'served'}"]) == 0
        )
        assert server.latency.requests == 2 * 3  # every chunk of both episodes went through it
    served, ours = (json.loads((tmp_path / f"{n}.json").read_text()) for n in ("served", "local"))
    assert served["per_task"] == ours["per_task"]
    assert served["clamped_chunk_fraction"] == ours["clamped_chunk_fraction"]
    [log] = (tmp_path / "served").glob("episodes-*.jsonl")
    header = json.loads(log.read_text().splitlines()[0])["header"]
    assert header["server"]["policy_sha256"] == weights_digest(policy_dir) and "policy" not in header

    with socket.socket() as s:  # nobody listens there: a user error, before any episode runs
        s.bind(("127.0.0.1", 0))
        url = f"ws://127.0.0.1:{s.getsockname()[1]}"
    args = [*common, "rollout.method=server", f"rollout.server={url}", f"output={tmp_path / 'x.json'}"]
    assert main(args) == 2
    assert "cannot reach the policy server" in capsys.readouterr().err


def test_rollout_stage_errors_are_user_errors(policy_dir, tmp_path, capsys):
    assert main(["rollout", "benchmark=sim_lift", f"output={tmp_path / 'm.json'}"]) == 2
    assert "missing `policy=`" in capsys.readouterr().err
    assert main(["rollout", "benchmark=sim_lift", "rollout.method=human", "output=x"]) == 2
    assert "rollout.method='human'" in capsys.readouterr().err
    args = ["rollout", "benchmark=sim_lift", f"policy={policy_dir}", "output=x", "rollout.env.kind=metaworld"]
    assert main(args) == 2
    assert "rollout.env.kind='metaworld'" in capsys.readouterr().err
