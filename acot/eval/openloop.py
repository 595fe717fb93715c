"""Open-loop evaluation on held-out LeRobot episodes: the real-robot protocol (AgiBot G1 / AgileX style).

    metrics = evaluate_openloop(runner, dataset_root, spec, OpenLoopConfig(val_fraction=0.1, split_seed=0))

Without a robot, a policy is scored against the demonstrations it did not train on: for every `stride`-th
frame of the held-out episodes it predicts a chunk from that frame's images, state and task, which is
compared with the recorded a[t : t + H] (padded steps past the episode end are excluded):

- `mse_per_dim` [a] and `mse`: squared error of the whole chunk, per action dimension;
- `chunk_start_mse_per_dim` and `chunk_start_l2`: error of a[t] alone, the action executed at once;
- `gripper_accuracy`: agreement of open/closed after thresholding the gripper dimension at the midpoint of
  its encoding (pm1: 0, binary01: 0.5, width: half the maximum width).

The held-out episodes default to the training run's validation split (`split_episodes` with the same
fraction and seed), so nothing the policy was trained on is scored.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from acot.data.chunks import chunk_delta_timestamps
from acot.data.spec import ACTION, STATE, DatasetSpec


@dataclass(frozen=True)
class OpenLoopConfig:
    episodes: tuple[int, ...] | None = None  # explicit held-out episodes; None: the training split's
    val_fraction: float = 0.1  # = train.data.val_fraction of the run
    split_seed: int = 0  # = train.seed of the run
    stride: int = 5  # evaluate every n-th frame
    batch_size: int = 8
    seed: int = 0

    def __post_init__(self):
        if self.stride < 1 or self.batch_size < 1:
            raise ValueError("openloop.stride and openloop.batch_size must be >= 1")
        if self.episodes is not None:
            object.__setattr__(self, "episodes", tuple(int(e) for e in self.episodes))


def gripper_threshold(spec: DatasetSpec) -> float:
    space = spec.action_space
    if space.gripper_encoding == "width":
        return float(space.gripper_width_max) / 2
    return {"pm1": 0.0, "binary01": 0.5}[space.gripper_encoding]


def held_out_episodes(root: Path, cfg: OpenLoopConfig) -> list[int]:
    if cfg.episodes is not None:
        return list(cfg.episodes)
    from acot.data import lerobot_files
    from acot.train.data import split_episodes

    frames = lerobot_files.load_frames(root, [ACTION])
    _, val = split_episodes(frames["episode_index"].to_numpy(np.int64), cfg.val_fraction, cfg.split_seed)
    if len(val) == 0:
        raise ValueError("openloop: no held-out episodes (val_fraction=0); pass openloop.episodes explicitly")
    return [int(e) for e in val]


def _to_uint8_hwc(image: Any) -> np.ndarray:
    x = np.asarray(image)
    if x.dtype != np.uint8:  # LeRobot decodes videos to float [3, H, W] in [0, 1]
        x = np.clip(np.round(x * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(np.moveaxis(x, 0, -1) if x.shape[0] == 3 else x)


def evaluate_openloop(
    policy: Any, root: str | Path, spec: DatasetSpec, cfg: OpenLoopConfig
) -> dict[str, Any]:
    """`policy`: a PolicyRunner (or anything with its `infer_batch`)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root)
    episodes = held_out_episodes(root, cfg)
    dataset = LeRobotDataset(
        "local/openloop",
        root=root,
        episodes=episodes,
        delta_timestamps=chunk_delta_timestamps(spec.chunk, spec.fps),
    )
    horizon, a = spec.chunk.action_horizon, spec.action_space.dim
    sq_sum, count = np.zeros(a), np.zeros(a)
    start_sq, start_l2 = [], []
    grip_hits = grip_total = 0
    g, threshold = spec.action_space.gripper_index, gripper_threshold(spec)

    def score(batch: list[tuple[dict, np.ndarray, np.ndarray]], seeds: list[int]) -> None:
        nonlocal grip_hits, grip_total
        outs = policy.infer_batch([b[0] for b in batch], seeds)
        for (_, truth, is_pad), out in zip(batch, outs):
            pred = np.asarray(out["actions"])[:horizon]  # [H, a]
            valid = ~is_pad[: len(pred)]
            err = (pred - truth[: len(pred)]) ** 2
            sq_sum[:] += err[valid].sum(axis=0)
            count[:] += valid.sum()
            start_sq.append(err[0])
            start_l2.append(float(np.linalg.norm(pred[0] - truth[0])))
            if g is not None:
                hits = (pred[valid, g] > threshold) == (truth[: len(pred)][valid, g] > threshold)
                grip_hits += int(hits.sum())
                grip_total += int(valid.sum())

    batch, seeds = [], []
    for i in range(0, len(dataset), cfg.stride):
        item = dataset[i]
        obs = {key: _to_uint8_hwc(item[key]) for key in spec.features.image_features}
        if STATE in item:
            obs[STATE] = np.asarray(item[STATE], np.float32)
        obs["prompt"] = item["task"]
        truth = np.asarray(item[ACTION], np.float32)[:horizon]  # [H, a]
        is_pad = np.asarray(item[f"{ACTION}_is_pad"], bool)[:horizon]
        batch.append((obs, truth, is_pad))
        seeds.append(cfg.seed + i)
        if len(batch) == cfg.batch_size:
            score(batch, seeds)
            batch, seeds = [], []
    if batch:
        score(batch, seeds)
    if not start_l2:
        raise ValueError(f"openloop: no frames in episodes {episodes} of {root}")
    mse = sq_sum / np.maximum(count, 1)
    return {
        "episodes": episodes,
        "frames": len(start_l2),
        "mse": float(mse.mean()),
        "mse_per_dim": mse.tolist(),
        "chunk_start_mse_per_dim": np.mean(start_sq, axis=0).tolist(),
        "chunk_start_l2": float(np.mean(start_l2)),
        "gripper_accuracy": grip_hits / grip_total if grip_total else None,
    }
