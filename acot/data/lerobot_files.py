"""Direct reads of a LeRobot v3 root: meta/info.json, meta/episodes, the frames parquet and video frame times.

LeRobot v3 stores many episodes per file: the data parquet holds every frame (vector features as fixed-size
lists), meta/episodes says where each episode lives, and each camera's episodes are consecutive spans of one
video file (``from_timestamp``/``to_timestamp``). Reading these directly, rather than through the torch Dataset,
is fast (no decoding) and still works on a dataset too broken for lerobot to load, which is what the QA gate needs.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq


def load_info(root: Path) -> dict:
    path = Path(root) / "meta" / "info.json"
    if not path.is_file():
        raise ValueError(
            f"{root} is not a LeRobot dataset: {path} is missing; point dataset= at a converted root"
        )
    info = json.loads(path.read_text())
    if info.get("codebase_version") != "v3.0":
        raise ValueError(
            f"{root} is LeRobot {info.get('codebase_version')!r}, this project reads v3.0; "
            "upgrade it with lerobot's v2.1 -> v3.0 conversion script or re-convert"
        )
    return info


def load_episodes(root: Path) -> pd.DataFrame:
    """meta/episodes (one row per episode, sorted), without the per-episode stats columns."""
    files = sorted((Path(root) / "meta" / "episodes").glob("*/*.parquet"))
    if not files:
        raise ValueError(
            f"{root}/meta/episodes has no parquet files: the dataset was not finalized; re-convert"
        )
    columns = [c for c in pq.read_schema(files[0]).names if not c.startswith("stats/")]
    episodes = pd.concat([pd.read_parquet(f, columns=columns) for f in files], ignore_index=True)
    return episodes.sort_values("episode_index", ignore_index=True)


def data_files(root: Path) -> list[Path]:
    """The frames parquet files of a v3 root, in episode order."""
    files = sorted((Path(root) / "data").glob("chunk-*/file-*.parquet"))
    if not files:
        raise ValueError(f"{root}/data has no parquet files: is this a LeRobot v3 root? (re-convert it)")
    return files


def load_frames(root: Path, keys: Sequence[str]) -> pd.DataFrame:
    """The frames table with the bookkeeping columns and ``keys`` (those present), sorted by episode (stably)."""
    files = data_files(root)
    wanted = ["episode_index", "frame_index", "timestamp", "task_index", *keys]
    tables = []
    for f in files:
        names = pq.read_schema(f).names
        tables.append(pq.read_table(f, columns=[c for c in wanted if c in names]))
    frames = pa.concat_tables(tables, promote_options="default").to_pandas()
    return frames.sort_values("episode_index", kind="stable", ignore_index=True)


def vector(column: pd.Series, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """A column of per-frame vectors as float64 [T, dim], and the mask of rows that were null or of wrong length.

    Bad rows become NaN so the finite check reports them once and later checks skip them.
    """
    out = np.full((len(column), dim), np.nan)
    bad = np.zeros(len(column), bool)
    for i, v in enumerate(column.to_numpy()):
        if v is None or len(v) != dim:
            bad[i] = True
        else:
            out[i] = v
    return out, bad


def video_span(root: Path, info: dict, episode: pd.Series, key: str) -> tuple[Path, float, float]:
    """(video file, from_timestamp, to_timestamp) of one camera of one episode (episodes share files in v3)."""
    path = Path(root) / info["video_path"].format(
        video_key=key,
        chunk_index=int(episode[f"videos/{key}/chunk_index"]),
        file_index=int(episode[f"videos/{key}/file_index"]),
    )
    return path, float(episode[f"videos/{key}/from_timestamp"]), float(episode[f"videos/{key}/to_timestamp"])


def video_frame_times(path: Path) -> np.ndarray:
    """Presentation times (s) of every frame of a video file; demuxing reads packets without decoding them."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        pts = [p.pts for p in container.demux(stream) if p.pts is not None]
        return np.sort(np.asarray(pts, dtype=np.float64) * float(stream.time_base))


def frames_in_span(times: np.ndarray, start: float, end: float, slack: float) -> np.ndarray:
    """Mask of frame times in [start, end), ``slack`` seconds early, for the rounding of the stored times."""
    return (times >= start - slack) & (times < end - slack)
