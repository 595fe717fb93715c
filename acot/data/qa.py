"""The dataset QA gate: checks a LeRobot v3 dataset against its benchmark's declared conventions.

The seed's pre-training checklist as code. A horizon of H=10 steps only has a meaning at a fixed rate; a one-frame
offset between images and actions ruins contact learning; a gripper in 0/1 where -1/1 is declared, or actions in
the wrong unit, silently skew normalisation; long idle tails after success teach the policy to stand still. Each
check yields ``Finding``s (error or warning) that name episode, frame, feature and a fix; any error fails the gate.

Files are read directly (``lerobot_files``; videos are demuxed, not decoded), which is much faster than the torch
Dataset and keeps working on a dataset too broken for lerobot to load.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import av
import numpy as np
import pandas as pd
from tqdm import tqdm

from acot.data.lerobot_files import (
    frames_in_span,
    load_episodes,
    load_frames,
    load_info,
    video_frame_times,
    video_span,
)
from acot.data.qa_checks import (
    Episode,
    Finding,
    check_action_bounds,
    check_episode_tasks,
    check_features,
    check_finite,
    check_fps,
    check_gripper,
    check_idle_tail,
    check_length,
    check_outliers,
    check_sync,
    check_tasks,
    check_timing,
    idle_tail_start,
    robust_scale,
    split_episodes,
)
from acot.data.spec import ACTION, STATE, DatasetSpec

__all__ = ["EpisodeSummary", "Finding", "QAReport", "idle_tail_start", "validate_dataset"]


@dataclass(frozen=True)
class EpisodeSummary:
    episode: int
    length: int
    tasks: tuple[str, ...]
    video_frames: dict[str, int]  # per camera, frames inside the episode's span of its video file
    idle_tail: int  # frames of the static tail (0: none long enough to report)
    errors: int = 0
    warnings: int = 0


@dataclass(frozen=True)
class QAReport:
    root: str
    benchmark: str
    num_episodes: int
    num_frames: int
    findings: tuple[Finding, ...]
    episodes: tuple[EpisodeSummary, ...] = field(default=())

    @property
    def errors(self) -> tuple[Finding, ...]:
        return tuple(f for f in self.findings if f.severity == "error")

    @property
    def warnings(self) -> tuple[Finding, ...]:
        return tuple(f for f in self.findings if f.severity == "warning")

    @property
    def ok(self) -> bool:
        """Warnings pass the gate; any error fails it."""
        return not self.errors

    @property
    def counts(self) -> dict[str, dict[str, int]]:
        """{check: {"error": n, "warning": m}} over all findings."""
        counts: dict[str, dict[str, int]] = {}
        for f in self.findings:
            counts.setdefault(f.check, {"error": 0, "warning": 0})[f.severity] += 1
        return counts

    def to_dict(self) -> dict:
        return {
            "ok": self.ok,
            "root": self.root,
            "benchmark": self.benchmark,
            "num_episodes": self.num_episodes,
            "num_frames": self.num_frames,
            "num_errors": len(self.errors),
            "num_warnings": len(self.warnings),
            "counts": self.counts,
            "findings": [asdict(f) for f in self.findings],
            "episodes": [asdict(e) for e in self.episodes],
        }

    def format_text(self) -> str:
        verdict = "PASSED" if self.ok else "FAILED"
        head = (
            f"QA {verdict}: {self.root} ({self.benchmark}): {self.num_episodes} episodes, {self.num_frames} frames, "
            f"{len(self.errors)} errors, {len(self.warnings)} warnings"
        )
        return "\n".join([head, *(f.format() for f in self.findings)])


# ---------------------------------------------------------------------------------------------------------------


def validate_dataset(root: Path, spec: DatasetSpec, *, progress: bool = True) -> QAReport:
    """Run every check on the LeRobot v3 dataset at ``root`` against ``spec``; errors make ``report.ok`` False."""
    root = Path(root)
    info = load_info(root)
    meta = load_episodes(root).set_index("episode_index", drop=False)
    tasks = pd.read_parquet(root / "meta" / "tasks.parquet")
    frames = load_frames(root, [k for k in (ACTION, STATE) if k in info.get("features", {})])
    episodes = split_episodes(frames, info, [k for k in (ACTION, STATE) if k in frames])
    fps = float(info.get("fps") or spec.fps)
    cameras = [k for k in spec.features.image_features if k in info.get("features", {})]

    findings = [*check_features(info, frames, spec), *check_fps(info, spec), *check_tasks(tasks, spec)]
    for e in sorted(set(meta.index) - {ep.index for ep in episodes}):
        msg = "the episode is empty (listed in meta/episodes, no frames)"
        findings.append(Finding("error", "length", msg, "drop the episode (re-convert)", e))
    # Action checks need a readable action of the declared size; a missing one is already an error above.
    check_actions = bool(episodes) and not any(
        f.check == "features" and f.feature == ACTION for f in findings
    )
    if check_actions:
        # Outliers are judged against the whole dataset, and so is their rate (error vs warning).
        median, scale = robust_scale(np.concatenate([ep.arrays[ACTION] for ep in episodes]))
        spikes = sum(
            (np.abs(ep.arrays[ACTION] - median) / scale > spec.qa.outlier_z).sum(0) for ep in episodes
        )
        outlier_is_error = spikes / len(frames) > spec.qa.outlier_fraction_error

    times: dict[Path, np.ndarray] = {}  # frame times per video file, shared by the episodes stored in it
    texts = {int(i): list(group) for i, group in tasks.groupby("task_index").groups.items()}
    summaries = []
    for ep in tqdm(episodes, desc="QA", unit="episode", disable=not progress):
        row = meta.loc[ep.index] if ep.index in meta.index else None
        video_frames = {}
        if row is not None:
            video_frames = {
                k: _video_frames(root, info, row, k, spec.qa.fps_tolerance, times) for k in cameras
            }
        found = [
            *check_length(ep, None if row is None else int(row["length"]), spec),
            *check_timing(ep, fps, spec.qa.fps_tolerance),
            *check_sync(ep, video_frames),
            *check_finite(ep),
            *check_episode_tasks(ep, None if row is None else list(row["tasks"]), texts),
        ]
        if check_actions and len(ep.frame_index):
            found += [*check_action_bounds(ep, spec), *check_gripper(ep, spec), *check_idle_tail(ep, spec)]
            found += check_outliers(ep, median, scale, outlier_is_error, spec)
        findings += found
        summaries.append(_summary(ep, found, video_frames, texts))
    return QAReport(str(root), spec.name, len(episodes), len(frames), tuple(findings), tuple(summaries))


def _summary(
    ep: Episode, found: list[Finding], video_frames: dict, texts: dict[int, list[str]]
) -> EpisodeSummary:
    severities = Counter(f.severity for f in found)
    idle = [f for f in found if f.check == "idle_tail"]
    return EpisodeSummary(
        episode=ep.index,
        length=len(ep.frame_index),
        tasks=tuple(t for i in sorted(set(ep.task_index.tolist())) for t in texts.get(i, [])),
        video_frames={k: v for k, v in video_frames.items() if isinstance(v, int)},
        idle_tail=len(ep.frame_index) - idle[0].frame if idle else 0,
        errors=severities["error"],
        warnings=severities["warning"],
    )


def _video_frames(
    root: Path, info: dict, meta: pd.Series, key: str, slack: float, times: dict[Path, np.ndarray]
) -> int | str:
    """Frame count of one camera in one episode, or the reason the video could not be read."""
    try:
        path, start, end = video_span(root, info, meta, key)
        if path not in times:
            times[path] = video_frame_times(path)
        return int(np.count_nonzero(frames_in_span(times[path], start, end, slack)))
    except (KeyError, OSError, av.FFmpegError) as e:
        return f"{type(e).__name__}: {e}"
