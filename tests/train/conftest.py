"""Shared fixtures: a tiny LeRobot dataset (4 episodes x 30 frames, two 32x32 cameras), its statistics, and a
factory of TrainJobs for the `tiny` preset sized to it (chunk H=6, H_ref=4)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from acot.configs import from_dict
from acot.data.spec import DatasetSpec
from acot.data.stats import compute_stats, lerobot_episode_source, load_stats, save_stats
from acot.model.config import model_config_from_dict
from acot.train.config import TrainConfig
from acot.train.loop import TrainJob
from tests.data.lerobot_fixtures import make_lerobot_dataset

SPEC = {
    "name": "tiny",
    "image_size": [32, 32],  # libsvtav1 needs >= 32 px
    "use_state": True,
    "chunk": {"action_horizon": 6, "ref_horizon": 4},
    "features": {"cameras": {"agentview": "front", "wrist": "wrist"}, "state_keys": ["proprio"]},
}
MODEL = {"preset": "tiny", "action_dim": 7, "state_dim": 8, "state_mode": "continuous", "max_token_len": 48}
TRAIN = {
    "steps": 6,
    "global_batch_size": 4,
    "micro_batch_size": 2,
    "log_every": 1,
    "eval_every": 3,
    "optim": {"lr": 1e-3, "warmup_steps": 2, "schedule": "cosine"},
    "checkpoint": {"every": 3, "keep_last": 2},
    "data": {"loader_workers": 0, "val_fraction": 0.25, "val_samples": 4},
}


@pytest.fixture(autouse=True)
def _offline_env(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path_factory.getbasetemp() / "hf_lerobot"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("RAY_USAGE_STATS_ENABLED", "0")
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    torch.set_num_threads(1)  # the CI box has 2 shared cores; more threads only contend


@pytest.fixture(scope="session")
def spec() -> DatasetSpec:
    return from_dict(DatasetSpec, SPEC)


@pytest.fixture(scope="session")
def dataset(tmp_path_factory, spec) -> tuple[Path, Path]:
    """(LeRobot root, stats JSON)."""
    os.environ.setdefault("HF_LEROBOT_HOME", str(tmp_path_factory.getbasetemp() / "hf_lerobot"))
    base = tmp_path_factory.mktemp("tiny_dataset")
    root = make_lerobot_dataset(base / "lerobot", spec, num_episodes=4, length=30)
    stats = base / "stats.json"
    save_stats(compute_stats(lerobot_episode_source(root, spec.chunk)), stats)
    return root, stats


def env_state_dataset(base: Path, length: int) -> tuple[DatasetSpec, Path, dict]:
    """The tiny dataset with a 3-wide observation.environment_state (what `object_state` trains on), under
    ``base``: (its spec, the LeRobot root, its statistics as plain lists, TrainJob's norm_stats)."""
    features = {**SPEC["features"], "env_state_keys": ["object"], "env_state_dim": 3}
    spec = from_dict(DatasetSpec, {**SPEC, "features": features})
    root = make_lerobot_dataset(base / "data", spec, num_episodes=4, length=length)
    save_stats(compute_stats(lerobot_episode_source(root, spec.chunk)), base / "stats.json")
    stats = {k: {n: v.tolist() for n, v in e.items()} for k, e in load_stats(base / "stats.json").items()}
    return spec, root, stats


def train_config(**overrides) -> TrainConfig:
    merged = {**TRAIN, **overrides}
    return from_dict(TrainConfig, merged, "train")


@pytest.fixture(scope="session")
def make_job(dataset, spec):
    root, stats = dataset

    def make(run_dir: Path, **train_overrides) -> TrainJob:
        norm = {k: {n: v.tolist() for n, v in e.items()} for k, e in load_stats(stats).items()}
        return TrainJob(
            train_config(**train_overrides), model_config_from_dict(MODEL), spec, root, norm, run_dir
        )

    return make
