"""Tiny, valid LeRobot v3 datasets for tests, written by lerobot itself, and ways to break them.

``make_lerobot_dataset`` goes through ``LeRobotDataset.create/add_frame/save_episode/finalize`` so every test
reads exactly the layout the converter produces (videos per camera, ``observation.state``, ``action``, a task
text per frame). The ``rewrite_*`` / ``truncate_video`` helpers corrupt a finished dataset by editing its files
afterwards, the way real datasets go wrong (hand-edited metadata, a dropped frame, a truncated video).

Typical use: build once per module, ``shutil.copytree`` per corruption (a build is ~1 s, a copy ~ms).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from acot.data.spec import ACTION, ENV_STATE, STATE, DatasetSpec

STATE_DIM = 8  # ee_pos (3) + ee_ori (3) + gripper_states (2), the LIBERO proprio layout
DEFAULT_TASKS = ("pick up the red cube", "put the can into the bin on the left")


# ---------------------------------------------------------------------------------------------------------------
# Valid datasets
# ---------------------------------------------------------------------------------------------------------------


def synthetic_episode(
    spec: DatasetSpec, length: int = 30, *, seed: int = 0, task: str = DEFAULT_TASKS[0]
) -> dict:
    """A smooth, in-bounds episode: sinusoidal arm commands, one gripper close, integrated state, moving squares.

    Amplitudes differ per dimension (some small) so a single in-bounds spike is a robust-z outlier.
    """
    rng = np.random.default_rng(seed)
    space = spec.action_space
    t = np.arange(length)[:, None] / max(length, 1)
    low, high = np.asarray(space.low), np.asarray(space.high)
    centre, half = (low + high) / 2, (high - low) / 2
    amp = half * np.linspace(0.05, 0.4, space.dim)
    action = centre + amp * np.sin(2 * np.pi * t + rng.uniform(0, 2 * np.pi, space.dim))
    if space.gripper_index is not None:
        closed = np.arange(length) >= length // 2
        if space.gripper_values is not None:
            open_, close = space.gripper_values
            action[:, space.gripper_index] = np.where(closed, close, open_)
        else:
            action[:, space.gripper_index] = np.where(closed, 0.2, 0.8) * space.gripper_width_max
    episode = {ACTION: action.astype(np.float32), "task": task}
    if _has_state(spec):
        episode[STATE] = (
            np.cumsum(action[:, [i % space.dim for i in range(STATE_DIM)]], axis=0) * 0.01
        ).astype(np.float32)
    h, w = spec.image_size
    for c, key in enumerate(spec.features.image_features):
        frames = np.zeros((length, h, w, 3), np.uint8)
        frames[..., c % 3] = 40
        side = max(h // 4, 2)
        for i in range(length):  # a bright square sweeping across the frame, one colour per camera
            y, x = (i * 3 + 5 * c) % (h - side), (i * 2) % (w - side)
            frames[i, y : y + side, x : x + side] = 255
        episode[key] = frames
        if c == 0 and spec.features.env_state_keys:  # the front square's corner: a function of the pixels
            corner = np.stack([(np.arange(length) * 3) % (h - side), (np.arange(length) * 2) % (w - side)], 1)
            env = np.zeros((length, spec.features.env_state_dim), np.float32)
            env[:, :2] = corner / h
            episode[ENV_STATE] = env
    return episode


def make_lerobot_dataset(
    root: Path,
    spec: DatasetSpec,
    episodes: Sequence[dict[str, np.ndarray]] | None = None,
    *,
    num_episodes: int = 3,
    length: int = 30,
    repo_id: str = "acot/test",
) -> Path:
    """Write a LeRobot v3 dataset at ``root`` (which must not exist) with the features ``spec`` declares.

    ``episodes``: dicts with ``action`` [T, a], optionally ``observation.state`` [T, s], camera frames
    ``observation.images.<name>`` [T, h, w, 3] uint8 and ``task`` (str); missing entries are synthesised.
    Default: ``num_episodes`` synthetic episodes of ``length`` frames alternating between two tasks.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    if episodes is None:
        episodes = [
            synthetic_episode(spec, length, seed=i, task=DEFAULT_TASKS[i % len(DEFAULT_TASKS)])
            for i in range(num_episodes)
        ]
    episodes = [_complete(spec, ep, seed=i) for i, ep in enumerate(episodes)]
    dataset = LeRobotDataset.create(repo_id, fps=spec.fps, features=_features(spec, episodes[0]), root=root)
    for ep in episodes:
        for i in range(len(ep[ACTION])):
            dataset.add_frame({k: (v if k == "task" else v[i]) for k, v in ep.items()})
        # Sequential encoding: a process pool costs more than it saves on 32x32 frames.
        dataset.save_episode(parallel_encoding=False)
    dataset.finalize()
    return Path(root)


def _has_state(spec: DatasetSpec) -> bool:
    return spec.use_state or bool(spec.features.state_keys)


def _complete(spec: DatasetSpec, episode: dict, *, seed: int) -> dict:
    filler = synthetic_episode(
        spec, len(episode[ACTION]), seed=seed, task=episode.get("task", DEFAULT_TASKS[0])
    )
    return {**filler, **{k: (v if k == "task" else np.asarray(v)) for k, v in episode.items()}}


def _features(spec: DatasetSpec, episode: dict) -> dict:
    h, w = spec.image_size
    features = {
        key: {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
        for key in spec.features.image_features
    }
    for key in (STATE, ENV_STATE, ACTION):
        if key in episode:
            features[key] = {"dtype": "float32", "shape": (episode[key].shape[1],), "names": None}
    return features


# ---------------------------------------------------------------------------------------------------------------
# Corruptions (edit the files of a finished dataset)
# ---------------------------------------------------------------------------------------------------------------


def rewrite_data(root: Path, fn: Callable[[pd.DataFrame], pd.DataFrame]) -> None:
    """Apply ``fn`` to the frames table (all data files concatenated) and write it back into one file.

    Vector features come as a column of numpy arrays and must stay so; the parquet schema is kept.
    """
    files = sorted((root / "data").glob("*/*.parquet"))
    schema = pq.read_schema(files[0])
    frames = pd.concat([pd.read_parquet(f) for f in files], ignore_index=True)
    for key in (ACTION, STATE):
        if key in frames:  # writable copies, so fn can assign element-wise
            frames[key] = [np.array(v, dtype=np.float32) for v in frames[key]]
    frames = fn(frames)
    for f in files:
        f.unlink()
    pq.write_table(pa.Table.from_pandas(frames, schema=schema, preserve_index=False), files[0])


def set_value(root: Path, key: str, episode: int, frame: int, value: float, dim: int | None = None) -> None:
    """Set one entry (``dim`` of a vector feature, or a scalar column) of one frame."""

    def edit(frames: pd.DataFrame) -> pd.DataFrame:
        row = frames.index[(frames.episode_index == episode) & (frames.frame_index == frame)][0]
        if dim is None:
            frames.loc[row, key] = value
        else:
            frames.at[row, key][dim] = value
        return frames

    rewrite_data(root, edit)


def rewrite_info(root: Path, fn: Callable[[dict], dict]) -> None:
    path = root / "meta" / "info.json"
    path.write_text(json.dumps(fn(json.loads(path.read_text())), indent=4))


def rewrite_tasks(root: Path, fn: Callable[[pd.DataFrame], pd.DataFrame]) -> None:
    """Edit meta/tasks.parquet: one row per task text (the index), column ``task_index``."""
    path = root / "meta" / "tasks.parquet"
    fn(pd.read_parquet(path)).to_parquet(path)


def rewrite_episodes(root: Path, fn: Callable[[pd.DataFrame], pd.DataFrame]) -> None:
    """Edit meta/episodes (each file in place): one row per episode, ``tasks`` lists its texts."""
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        fn(pd.read_parquet(path)).to_parquet(path, index=False)


def truncate_video(root: Path, video_key: str, drop_last: int) -> None:
    """Drop the last ``drop_last`` frames of a camera's video file (the last episode loses them).

    Remuxes packets without re-encoding, like a recording that stopped early.
    """
    (path,) = sorted((root / "videos" / video_key).glob("*/*.mp4"))[-1:]
    tmp = path.with_suffix(".tmp.mp4")
    with av.open(str(path)) as src, av.open(str(tmp), "w") as dst:
        stream_in = src.streams.video[0]
        stream_out = dst.add_stream_from_template(stream_in, opaque=True)
        packets = [p for p in src.demux(stream_in) if p.pts is not None]
        keep = sorted(p.pts for p in packets)[: len(packets) - drop_last]
        cutoff = keep[-1]
        for packet in packets:
            if packet.pts <= cutoff:
                packet.stream = stream_out
                dst.mux(packet)
    tmp.replace(path)
