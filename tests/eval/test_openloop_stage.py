"""`acot openloop` end to end on the real-robot benchmark: a tiny agibot_g1-shaped dataset and policy, metrics
JSON + MLflow; and that `benchmark=agibot_g1` builds its spec, model and safety configs."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from acot.model.policy import ACoTPolicy
from acot.model.weights import save_policy
from pipelines.cli import compose, main
from pipelines.common import dataset_spec, model_config
from tests.data.lerobot_fixtures import STATE_DIM, make_lerobot_dataset

# The real benchmark at 32 px (the model resizes anyway), so the three videos encode in a second.
BENCHMARK = ["benchmark=agibot_g1", "benchmark.spec.image_size=[32,32]"]
EPISODES = 4


@pytest.fixture(scope="module")
def spec():
    return dataset_spec(compose(BENCHMARK))


@pytest.fixture(scope="module")
def dataset(spec, tmp_path_factory):
    return make_lerobot_dataset(tmp_path_factory.mktemp("g1") / "ds", spec, num_episodes=EPISODES, length=36)


@pytest.fixture(scope="module")
def policy_dir(spec, tmp_path_factory):
    torch.manual_seed(0)
    cfg = model_config(compose([*BENCHMARK, "model=tiny", "+model.max_token_len=48"]), spec, STATE_DIM)
    unit = lambda d: {"mean": [0.0] * d, "std": [1.0] * d}  # noqa: E731
    a = spec.action_space.dim
    stats = {"state": unit(STATE_DIM), "actions": unit(a), "coarse_actions": unit(a)}
    return save_policy(tmp_path_factory.mktemp("run") / "policy", ACoTPolicy(cfg), cfg, stats)


def test_agibot_g1_composes_into_spec_model_and_safety():
    from pipelines.serve import policy_settings

    cfg = compose(["benchmark=agibot_g1"])
    spec = dataset_spec(cfg)
    space = spec.action_space
    assert (spec.fps, spec.chunk.action_horizon, spec.use_state) == (30, 30, True)
    assert (space.kind, space.dim, space.gripper_index) == ("absolute_joint", 16, 7)
    assert space.low[7] == space.low[15] == 0.0 and space.high[15] == 1.0
    model = model_config(cfg, spec, 16)
    # the benchmark's 16 dims, padded with zeros to pi0.5's 32 by the real-robot (official) recipe
    assert (model.action_dim, model.action_horizon, model.state_mode) == (32, 30, "continuous")
    assert model.image_keys == spec.features.image_features and len(model.image_keys) == 3
    _, safety = policy_settings(cfg)
    assert len(safety.low) == len(safety.high) == 16 and safety.gripper_index == 7


def test_openloop_stage(spec, dataset, policy_dir, tmp_path):
    from mlflow import MlflowClient

    from acot.train.data import split_episodes

    out, uri = tmp_path / "metrics" / "openloop.json", f"sqlite:///{tmp_path / 'mlflow.db'}"
    args = [
        "openloop",
        *BENCHMARK,
        f"policy={policy_dir}",
        f"dataset={dataset}",
        f"output={out}",
        "openloop.stride=5",
        "serve.inference.action_steps=2",
        "serve.inference.ear_steps=2",
        "serve.inference.device=cpu",
        f"mlflow.tracking_uri={uri}",
    ]
    assert main(args) == 0
    m = json.loads(out.read_text())
    _, val = split_episodes(np.arange(EPISODES), 0.1, seed=0)  # the training run's default split
    assert m["benchmark"] == "agibot_g1" and m["policy"] == str(policy_dir.resolve())
    assert m["episodes"] == val.tolist() and m["frames"] == math.ceil(36 * len(val) / 5)
    assert len(m["mse_per_dim"]) == len(m["chunk_start_mse_per_dim"]) == spec.action_space.dim
    assert all(math.isfinite(x) for x in [m["mse"], m["chunk_start_l2"], *m["mse_per_dim"]])
    assert 0.0 <= m["gripper_accuracy"] <= 1.0

    run_id = json.loads((tmp_path / "metrics" / "openloop.mlflow" / "mlflow_run.json").read_text())["run_id"]
    run = MlflowClient(uri).get_run(run_id)
    assert run.data.metrics["mse"] == pytest.approx(m["mse"]) and "mse/15" in run.data.metrics
    assert run.data.params["openloop.stride"] == "5" and run.data.tags["stage"] == "openloop"


def test_openloop_stage_errors_are_user_errors(dataset, policy_dir, tmp_path, capsys):
    out = f"output={tmp_path / 'm.json'}"
    assert main(["openloop", *BENCHMARK, f"dataset={dataset}", out]) == 2
    assert "missing `policy=`" in capsys.readouterr().err
    assert main(["openloop", *BENCHMARK, f"policy={tmp_path / 'nope'}", f"dataset={dataset}", out]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["openloop", *BENCHMARK, f"policy={policy_dir}", out]) == 2
    assert "missing `dataset=`" in capsys.readouterr().err
    assert main(["openloop", *BENCHMARK, f"policy={policy_dir}", f"dataset={dataset}"]) == 2
    assert "missing `output=`" in capsys.readouterr().err
    assert main(["openloop", *BENCHMARK, "+openloop.strid=2"]) == 2
    assert "Did you mean 'stride'" in capsys.readouterr().err
