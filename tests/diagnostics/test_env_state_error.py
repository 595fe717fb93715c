"""scripts/diagnostics/env_state_error.py: per-task, per-dimension held-out error of a trained policy's state readout."""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from acot.model.config import ConditioningConfig, model_config_from_dict
from acot.model.weights import load_policy, save_policy
from acot.train import data as D
from tests.train.conftest import MODEL, env_state_dataset

module_spec = importlib.util.spec_from_file_location(
    "env_state_error", Path(__file__).resolve().parents[2] / "scripts" / "diagnostics" / "env_state_error.py"
)
env_state_error = importlib.util.module_from_spec(module_spec)
module_spec.loader.exec_module(env_state_error)


def test_rmse_per_task_and_dimension_matches_a_direct_computation(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_LEROBOT_HOME", str(tmp_path / "hf"))
    torch.manual_seed(0)
    spec, root, stats = env_state_dataset(tmp_path, length=12)
    cfg = dataclasses.replace(
        model_config_from_dict(MODEL), conditioning=ConditioningConfig(kind="object_state", env_state_dim=3)
    )
    from acot.model.policy import ACoTPolicy

    save_policy(tmp_path / "policy", ACoTPolicy(cfg), cfg, stats)
    result = env_state_error.env_state_error(
        tmp_path / "policy", root, spec, val_fraction=0.5, seed=0, batch=5
    )

    # The reference: every held-out frame alone through sample_actions' estimate, un-normalised, in cm.
    policy, _, _ = load_policy(tmp_path / "policy")
    policy.eval()
    table = D.EpisodeTable.load(root)
    frames = np.flatnonzero(np.isin(table.episode_index, result["episodes"]))
    norm = env_state_error.Normalizer.from_stats(stats)
    data = D.ChunkDataset(root, spec, cfg, norm, table, frame_cache=None, augment=None, seed=0)
    with torch.no_grad():
        est = [
            policy.sample_actions(D.Collate(cfg, 0, 1)([data[(int(f), 0)]])["obs"])["env_state"][0]
            for f in frames
        ]
    error = (norm.unnormalize("env_state", torch.stack(est)).numpy() - table.env_state[frames]) * 100
    assert len(result["episodes"]) == 2 and sum(t["frames"] for t in result["per_task"].values()) == len(
        frames
    )
    for name, row in result["per_task"].items():
        task = next(i for i, text in table.tasks.items() if text == name)
        rows = table.task_index[frames] == task
        want = np.sqrt((error[rows] ** 2).mean(axis=0))
        assert row["rmse_per_dim"][2] is None  # the fixture's third dimension is always 0: an unused slot
        np.testing.assert_allclose(row["rmse_per_dim"][:2], want[:2], rtol=1e-3, atol=1e-3)

    # Binned by the object's distance from the gripper (the norm of its offset): a split at the median
    # distance puts every frame in one of two bins, each with its own RMSE.
    distance = np.linalg.norm(table.env_state[frames] * 100, axis=1)
    edges = [0.0, float(np.median(distance)), float(distance.max()) + 1.0]
    binned = env_state_error.env_state_error(
        tmp_path / "policy", root, spec, val_fraction=0.5, seed=0, batch=5, distance_edges=edges
    )
    for name, row in binned["per_task"].items():
        task = next(i for i, text in table.tasks.items() if text == name)
        rows = table.task_index[frames] == task
        bins = row["by_distance"]["slot 0"]
        assert [(b["lo"], b["hi"]) for b in bins] == list(zip(edges, edges[1:]))
        assert sum(b["frames"] for b in bins) == rows.sum()
        for b in bins:
            inside = rows & (distance >= b["lo"]) & (distance < b["hi"])
            assert b["frames"] == inside.sum()
            if inside.any():
                want = np.sqrt((error[inside] ** 2).mean(axis=0))
                np.testing.assert_allclose(b["rmse_per_dim"], want, rtol=1e-3, atol=1e-3)
    with pytest.raises(ValueError, match="increasing edges"):
        env_state_error.env_state_error(tmp_path / "policy", root, spec, 0.5, 0, distance_edges=[3.0, 1.0])
    with pytest.raises(ValueError, match="slot-size"):
        env_state_error.env_state_error(
            tmp_path / "policy", root, spec, 0.5, 0, distance_edges=[0.0, 1.0], slot_size=2
        )

    plain = model_config_from_dict(MODEL)
    save_policy(tmp_path / "plain", ACoTPolicy(plain), plain, stats)
    with pytest.raises(ValueError, match=r"model\.conditioning\.kind=none"):
        env_state_error.env_state_error(tmp_path / "plain", root, spec, val_fraction=0.5, seed=0)
