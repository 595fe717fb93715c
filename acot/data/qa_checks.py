"""The QA gate's checks (acot/data/qa.py runs them): each yields ``Finding``s, an error or a warning that names
episode, frame, feature and a fix. Dataset-level checks read the metadata; episode-level ones one episode's
frames (``Episode``)."""

from __future__ import annotations

import difflib
import itertools
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd

from acot.data.lerobot_files import vector
from acot.data.spec import ACTION, ENV_STATE, STATE, DatasetSpec

Severity = Literal["error", "warning"]

_BOUNDS_ATOL = 1e-5  # float32 round-off of values written exactly at a bound
_GRIPPER_ATOL = 1e-3  # discrete gripper commands stored as float32 (and sometimes smoothed by 1e-4)
_NORMAL_MAD = 1.4826  # MAD -> standard deviation for a normal distribution


# ---------------------------------------------------------------------------------------------------------------
# Report model
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Finding:
    severity: Severity
    check: str
    message: str
    fix: str
    episode: int | None = None  # None: the finding concerns the whole dataset
    frame: int | None = None  # first offending frame (frame_index within the episode)
    feature: str | None = None

    def format(self) -> str:
        where = "dataset" if self.episode is None else f"episode {self.episode}"
        where += "" if self.frame is None else f" frame {self.frame}"
        where += "" if self.feature is None else f" {self.feature}"
        return f"{self.severity.upper():7} [{self.check}] {where}: {self.message} -> fix: {self.fix}"


# ---------------------------------------------------------------------------------------------------------------
# Idle tails (also used by the converter to trim them)
# ---------------------------------------------------------------------------------------------------------------


def idle_tail_start(
    actions: np.ndarray, states: np.ndarray | None, eps: float, min_frames: int
) -> int | None:
    """First frame of a static tail at least ``min_frames`` long, or None.

    A frame is static when neither the action nor the state moves by ``eps`` or more (max over dimensions) from
    the previous frame. The tail ``[start:]`` repeats frame ``start - 1``, so trimming keeps ``[:start]``, which
    still ends on the final pose. Pass ``states`` for delta actions: a constant non-zero delta moves the robot,
    which only the state shows.
    """
    assert actions.ndim == 2, f"actions must be [T, a], got {actions.shape}"
    steps = np.abs(np.diff(actions, axis=0)).max(axis=1, initial=0.0)
    if states is not None:
        assert states.ndim == 2 and len(states) == len(actions), "states must be [T, s] with T as in actions"
        steps = np.maximum(steps, np.abs(np.diff(states, axis=0)).max(axis=1, initial=0.0))
    moving = np.flatnonzero(~(steps < eps))  # NaN counts as moving: a broken frame is not idle
    start = int(moving[-1]) + 2 if len(moving) else 1  # steps[i] compares frames i and i+1
    return start if len(actions) - start >= min_frames and len(actions) >= 2 else None


# ---------------------------------------------------------------------------------------------------------------
# Dataset-level checks
# ---------------------------------------------------------------------------------------------------------------


def check_features(info: dict, frames: pd.DataFrame, spec: DatasetSpec) -> Iterator[Finding]:
    features = info.get("features", {})
    for key in spec.features.image_features:
        feature = features.get(key)
        if feature is None or feature.get("dtype") not in ("video", "image"):
            msg = f"camera is missing (the dataset has {sorted(k for k in features if 'image' in k)})"
            fix = "re-convert with features.cameras mapping a raw image key to it, or drop it from the spec"
            yield Finding("error", "features", msg, fix, feature=key)
        elif (size := tuple(feature["shape"][:2])) != spec.image_size:
            msg, fix = f"frames are {size}, the spec declares {spec.image_size}", "re-convert at image_size"
            yield Finding("error", "features", msg, fix, feature=key)
    if (spec.use_state or spec.features.state_keys) and STATE not in frames:
        msg = f"missing, but the spec declares state (state_keys={list(spec.features.state_keys)})"
        fix = "re-convert with features.state_keys naming raw obs keys present in the demos"
        yield Finding("error", "features", msg, fix, feature=STATE)
    env = features.get(ENV_STATE)
    if spec.features.env_state_keys and (
        env is None or tuple(env["shape"]) != (spec.features.env_state_dim,)
    ):
        # a warning: only a conditioning extension trains on it; every policy can still be trained and evaluated
        got = "missing" if env is None else f"shaped {tuple(env['shape'])}"
        msg = f"{got}, but the spec declares env_state_keys={list(spec.features.env_state_keys)} "
        msg += f"({spec.features.env_state_dim} wide); the `sim` recipe (model.conditioning.kind=object_state) cannot train on this dataset"
        fix = "re-convert with the spec's features.env_state_keys / env_state_dim"
        yield Finding("warning", "features", msg, fix, feature=ENV_STATE)
    if ACTION not in frames:
        yield Finding(
            "error", "features", "missing", "re-convert; every frame needs an action", feature=ACTION
        )
    elif (dim := _dim(info, ACTION)) != spec.action_space.dim:
        msg = f"{dim} dimensions, action_space.dim is {spec.action_space.dim}"
        fix = f"declare action_space.dim={dim} (with its bounds) or re-convert the intended action"
        yield Finding("error", "features", msg, fix, feature=ACTION)


def check_fps(info: dict, spec: DatasetSpec) -> Iterator[Finding]:
    fps = info.get("fps")
    if fps != spec.fps:
        h = spec.chunk.action_horizon
        msg = f"info.json fps={fps}, the benchmark declares fps={spec.fps}"
        fix = f"re-convert with fps={spec.fps} (H={h} steps must mean {h / spec.fps:.2f} s) or fix the benchmark"
        yield Finding("error", "fps", msg, fix)
    for key in spec.features.image_features:
        video_fps = info.get("features", {}).get(key, {}).get("info", {}).get("video.fps")
        if video_fps is not None and video_fps != fps:
            msg, fix = (
                f"video encoded at {video_fps} fps, dataset fps={fps}",
                "re-encode the videos (re-convert)",
            )
            yield Finding("error", "fps", msg, fix, feature=key)


def check_tasks(tasks: pd.DataFrame, spec: DatasetSpec) -> Iterator[Finding]:
    for task_index, texts in tasks.groupby("task_index").groups.items():  # texts: the table's index
        if len(texts) > 1:
            msg = f"task_index {task_index} has {len(texts)} texts: {list(texts)}"
            fix = "give each instruction its own task_index, or merge them into one text (re-convert)"
            yield Finding("error", "task_text", msg, fix)
        if any(not str(t).strip() for t in texts):
            yield Finding("error", "task_text", f"task_index {task_index} has an empty text", "fill it in")
    normal = sorted((int(i), " ".join(str(t).lower().split())) for t, i in zip(tasks.index, tasks.task_index))
    threshold = spec.qa.paraphrase_similarity
    for (i, a), (j, b) in itertools.combinations(normal, 2):
        if i == j:  # two texts of one index: already an error above
            continue
        matcher = difflib.SequenceMatcher(None, a, b)
        # quick_ratio bounds ratio from above and is cheap: most pairs stop there.
        if matcher.quick_ratio() >= threshold and (ratio := matcher.ratio()) >= threshold:
            msg = f"tasks {i} {a!r} and {j} {b!r} are near-duplicates (similarity {ratio:.2f})"
            fix = "merge them into one task_index if they are the same task; keep only deliberate paraphrases"
            yield Finding("warning", "paraphrase", msg, fix)


def robust_scale(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension median and scale of [N, d] values, NaN ignored: max(1.4826 MAD, std).

    On dense, roughly normal dimensions the two agree. On sparse ones (a rotation used only in a few frames of
    each episode, a correction) the MAD collapses towards 0 and would make every legitimate move an outlier;
    the std still reflects those moves, while a real glitch (a spike, a unit mix-up) stays many stds out. A
    dimension that is exactly constant gets an infinite scale and only the bounds check.
    """
    median = np.nanmedian(values, axis=0)
    scale = np.maximum(_NORMAL_MAD * np.nanmedian(np.abs(values - median), axis=0), np.nanstd(values, axis=0))
    return median, np.where(scale > 0, scale, np.inf)


# ---------------------------------------------------------------------------------------------------------------
# Per-episode checks
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Episode:
    index: int
    frame_index: np.ndarray  # [T], in stored row order
    timestamp: np.ndarray  # [T]
    task_index: np.ndarray  # [T]
    arrays: dict[str, np.ndarray]  # feature -> [T, d] float64, NaN where non-finite or unreadable
    bad_rows: dict[str, np.ndarray]  # feature -> [T] rows that were null or of the wrong length

    def frame(self, mask: np.ndarray) -> int:
        """frame_index of the first row where ``mask`` holds."""
        return int(self.frame_index[np.flatnonzero(mask)[0]])


def split_episodes(frames: pd.DataFrame, info: dict, keys: Sequence[str]) -> list[Episode]:
    episodes = []
    for index, rows in frames.groupby("episode_index", sort=True):
        arrays, bad_rows = {}, {}
        for key in keys:
            arrays[key], bad_rows[key] = vector(rows[key], _dim(info, key))
            arrays[key][~np.isfinite(arrays[key])] = np.nan
        episodes.append(
            Episode(
                index=int(index),
                frame_index=rows["frame_index"].to_numpy(),
                timestamp=rows["timestamp"].to_numpy(np.float64),
                task_index=rows["task_index"].to_numpy(),
                arrays=arrays,
                bad_rows=bad_rows,
            )
        )
    return episodes


def check_length(ep: Episode, meta_length: int | None, spec: DatasetSpec) -> Iterator[Finding]:
    n = len(ep.frame_index)
    if meta_length is not None and meta_length != n:
        msg, fix = f"meta/episodes says {meta_length} frames, the data has {n} rows", "re-convert"
        yield Finding("error", "sync", msg, fix, ep.index)
    if n < spec.min_episode_length:  # (empty episodes have no rows at all: see validate_dataset)
        msg = f"{n} frames < chunk.action_horizon={spec.min_episode_length}: no unpadded training target"
        fix = "drop the episode, or lower chunk.action_horizon if such short demos are intended"
        yield Finding("error", "length", msg, fix, ep.index)


def check_timing(ep: Episode, fps: float, tolerance: float) -> Iterator[Finding]:
    expected = np.arange(len(ep.frame_index))
    if (jump := ep.frame_index != expected).any():
        k = int(np.flatnonzero(jump)[0])  # the first frame missing (or out of place)
        msg, fix = f"frame_index jumps at row {k} (frames dropped or duplicated)", "re-convert"
        yield Finding("error", "sync", msg, fix, ep.index, k, "frame_index")
    steps = np.diff(ep.timestamp)
    finite = np.isfinite(steps)
    if (back := finite & (steps <= 0)).any():
        k = np.flatnonzero(back)[0] + 1
        msg = f"timestamps not increasing ({ep.timestamp[k - 1]:.4f} s -> {ep.timestamp[k]:.4f} s)"
        fix = "re-record at a fixed rate, or re-convert: lerobot derives timestamps from frame_index"
        yield Finding("error", "fps", msg, fix, ep.index, int(ep.frame_index[k]), "timestamp")
    if (jitter := finite & (steps > 0) & (np.abs(steps - 1.0 / fps) > tolerance)).any():
        k = np.flatnonzero(jitter)[0] + 1
        msg = (
            f"{int(jitter.sum())} steps deviate from 1/fps={1 / fps:.4f} s by more than {tolerance:g} s "
            f"(first: {steps[k - 1]:.4f} s)"
        )
        fix = "re-record at a fixed rate (or resample to the declared fps before conversion)"
        yield Finding("error", "fps", msg, fix, ep.index, int(ep.frame_index[k]), "timestamp")


def check_sync(ep: Episode, video_frames: dict[str, int | str]) -> Iterator[Finding]:
    n = len(ep.frame_index)
    for key, count in video_frames.items():
        if isinstance(count, str):
            yield Finding("error", "sync", f"video unreadable: {count}", "re-convert", ep.index, feature=key)
        elif count != n:
            msg = f"video has {count} frames in the episode's span, the data has {n} rows"
            fix = "re-encode the camera (re-convert): each camera needs one frame per state/action row"
            yield Finding("error", "sync", msg, fix, ep.index, feature=key)
    for key, bad in ep.bad_rows.items():
        if bad.any():
            msg, fix = f"{int(bad.sum())} rows are null or of the wrong length", "re-convert"
            yield Finding("error", "sync", msg, fix, ep.index, ep.frame(bad), key)


def check_finite(ep: Episode) -> Iterator[Finding]:
    fix = "repair or drop the episode: NaN/Inf poisons the normalisation statistics and the loss"
    for key, values in {**ep.arrays, "timestamp": ep.timestamp[:, None]}.items():
        bad = ~np.isfinite(values).all(axis=1) & ~ep.bad_rows.get(key, np.zeros(len(values), bool))
        if bad.any():
            yield Finding(
                "error", "finite", f"{int(bad.sum())} frames hold NaN/Inf", fix, ep.index, ep.frame(bad), key
            )


def check_action_bounds(ep: Episode, spec: DatasetSpec) -> Iterator[Finding]:
    space = spec.action_space
    action = ep.arrays[ACTION]
    limits = "joint limits" if space.kind == "absolute_joint" else "declared bounds"
    for d in range(space.dim):
        out = (action[:, d] < space.low[d] - _BOUNDS_ATOL) | (action[:, d] > space.high[d] + _BOUNDS_ATOL)
        if d != space.gripper_index and out.any():
            value = action[np.flatnonzero(out)[0], d]
            msg = f"dim {d} = {value:.4g} outside {limits} [{space.low[d]:g}, {space.high[d]:g}] ({out.sum()} frames)"
            fix = f"check the action's unit/scaling at conversion (kind={space.kind}) or declare the true bounds"
            yield Finding("error", "action_bounds", msg, fix, ep.index, ep.frame(out), ACTION)


def check_outliers(
    ep: Episode, median: np.ndarray, scale: np.ndarray, is_error: np.ndarray, spec: DatasetSpec
) -> Iterator[Finding]:
    action = ep.arrays[ACTION]
    z = np.abs(action - median) / scale
    fix = "inspect the episode's curves; drop it or fix the recording (teleop glitch, unit mix-up)"
    for d in range(spec.action_space.dim):
        spike = z[:, d] > spec.qa.outlier_z
        if d != spec.action_space.gripper_index and spike.any():
            k = np.flatnonzero(spike)[0]
            msg = (
                f"dim {d} = {action[k, d]:.4g} is {z[k, d]:.1f} robust std from the dataset median {median[d]:.4g} "
                f"({spike.sum()} frames)"
            )
            severity = "error" if is_error[d] else "warning"
            yield Finding(severity, "action_outlier", msg, fix, ep.index, ep.frame(spike), ACTION)


def check_gripper(ep: Episode, spec: DatasetSpec) -> Iterator[Finding]:
    space = spec.action_space
    if space.gripper_index is None:
        return
    g = ep.arrays[ACTION][:, space.gripper_index]
    finite = np.isfinite(g)
    if space.gripper_values is None:  # a continuous width
        bad = finite & ((g < -_GRIPPER_ATOL) | (g > space.gripper_width_max + _GRIPPER_ATOL))
        fix = f"convert the gripper width to the declared unit (0..{space.gripper_width_max:g})"
    else:
        bad = finite & (np.abs(g[:, None] - np.asarray(space.gripper_values)).min(axis=1) > _GRIPPER_ATOL)
        fix = _gripper_fix(g[finite], space.gripper_encoding)
    if bad.any():
        value = g[np.flatnonzero(bad)[0]]
        msg = f"gripper (dim {space.gripper_index}) = {value:.4g} is not {space.gripper_encoding} ({bad.sum()} frames)"
        yield Finding("error", "gripper", msg, fix, ep.index, ep.frame(bad), ACTION)


def _gripper_fix(g: np.ndarray, declared: str) -> str:
    """Name the encoding the data seems to use and the mapping to the declared one."""
    values = np.unique(np.round(g, 3))
    if declared == "pm1" and np.isin(values, (0.0, 1.0)).all():
        return "the data looks 0/1-encoded: map gripper to -1/1 (2 * g - 1) at conversion"
    if declared == "binary01" and np.isin(values, (-1.0, 1.0)).all():
        return "the data looks -1/1-encoded: map gripper to 0/1 ((g + 1) / 2) at conversion"
    return (
        "binarise the gripper command to the declared open/closed values, or declare gripper_encoding=width"
    )


def check_idle_tail(ep: Episode, spec: DatasetSpec) -> list[Finding]:
    qa = spec.qa
    start = idle_tail_start(ep.arrays[ACTION], ep.arrays.get(STATE), qa.idle_motion_eps, qa.idle_tail_frames)
    if start is None:
        return []
    msg = f"static for the last {len(ep.frame_index) - start} frames (no action/state change > {qa.idle_motion_eps:g})"
    fix = "re-convert with trim_idle_tail=true"
    if spec.trim_idle_tail:
        fix = "the converter should have trimmed it: use the same qa.idle_motion_eps at conversion"
    return [Finding("warning", "idle_tail", msg, fix, ep.index, int(ep.frame_index[start]))]


def check_episode_tasks(
    ep: Episode, listed: Sequence[str] | None, texts: dict[int, list[str]]
) -> Iterator[Finding]:
    used = sorted(set(ep.task_index.tolist()))
    if unknown := [i for i in used if i not in texts]:
        msg, fix = (
            f"task_index {unknown} not in meta/tasks.parquet",
            "re-convert: the task was never registered",
        )
        yield Finding("error", "task_text", msg, fix, ep.index, feature="task_index")
    elif listed is not None and sorted(listed) != sorted(given := [t for i in used for t in texts[i]]):
        msg = f"meta/episodes lists {list(listed)}, the frames' task_index give {given}"
        yield Finding("error", "task_text", msg, "re-convert: metadata and frames disagree", ep.index)


# ---------------------------------------------------------------------------------------------------------------
# The gate


def _dim(info: dict, key: str) -> int:
    return int(np.prod(info["features"][key]["shape"]))
