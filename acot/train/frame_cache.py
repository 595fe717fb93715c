"""Decode-once frame cache: every camera's video decoded a single time into a uint8 ``.npy`` per camera.

Random access into AV1/H.264 videos costs a seek plus the decode of a whole GOP per sample, which starves a
VLA model of images on a CPU box. A dataset that fits in memory is decoded sequentially once (each video file
front to back, which is what codecs are fast at) into ``[N, h, w, 3]`` arrays in dataset index order. Training
workers memory-map them, so the operating system shares one copy between all workers on a node and a restarted
worker group starts without decoding again.

The cache is keyed by a fingerprint of the dataset (frame count, video file names and sizes) and written
atomically (temporary files renamed into place), so a stale or half-written cache is never read.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import av
import numpy as np

from acot.data import lerobot_files
from acot.jsonio import write_json

FrameCache = Mapping[str, np.ndarray]  # camera key -> [N, h, w, 3] uint8 (memory-mapped)


def cache_bytes(root: Path, keys: Sequence[str]) -> int:
    """Size the cache of ``keys`` would have, from meta/info.json (no decoding)."""
    info = lerobot_files.load_info(root)
    total = 0
    for key in keys:
        h, w, c = info["features"][key]["shape"]
        total += int(info["total_frames"]) * h * w * c
    return total


def _fingerprint(root: Path, keys: Sequence[str]) -> str:
    info = lerobot_files.load_info(root)
    videos = sorted(p for key in keys for p in (Path(root) / "videos" / key).rglob("*.mp4"))
    parts = [str(info["total_frames"]), *(f"{p.relative_to(root)}:{p.stat().st_size}" for p in videos)]
    return hashlib.sha256("\n".join(parts).encode()).hexdigest()[:16]


def open_frame_cache(root: Path, cache_dir: Path, keys: Sequence[str]) -> FrameCache:
    """Memory-map the cache of ``keys`` for the dataset at ``root``, building it first if needed.

    Call from one process per node (e.g. rank 0, then a barrier); the others call again and only map.
    """
    cache_dir = Path(cache_dir)
    fingerprint = _fingerprint(root, keys)
    manifest = cache_dir / "manifest.json"
    if not (manifest.is_file() and json.loads(manifest.read_text()).get("fingerprint") == fingerprint):
        _build(root, cache_dir, keys)
        write_json(manifest, {"fingerprint": fingerprint, "keys": list(keys), "root": str(root)})
    return {key: np.load(cache_dir / f"{key}.npy", mmap_mode="r") for key in keys}


def _build(root: Path, cache_dir: Path, keys: Sequence[str]) -> None:
    info = lerobot_files.load_info(root)
    episodes = lerobot_files.load_episodes(root)
    fps = float(info["fps"])
    cache_dir.mkdir(parents=True, exist_ok=True)
    for key in keys:
        h, w, c = info["features"][key]["shape"]
        tmp = cache_dir / f"{key}.tmp.npy"
        out = np.lib.format.open_memmap(
            tmp, mode="w+", dtype=np.uint8, shape=(int(info["total_frames"]), h, w, c)
        )
        by_file: dict[Path, list] = {}
        for _, ep in episodes.iterrows():
            path, start, end = lerobot_files.video_span(root, info, ep, key)
            by_file.setdefault(path, []).append((ep, start, end))
        for path, spans in by_file.items():
            times, frames = _decode(path)
            for ep, start, end in spans:
                picked = frames[lerobot_files.frames_in_span(times, start, end, slack=0.5 / fps)]
                first, last = int(ep["dataset_from_index"]), int(ep["dataset_to_index"])
                if len(picked) != last - first:
                    raise ValueError(
                        f"{path} holds {len(picked)} frames of episode {int(ep['episode_index'])} for {key}, "
                        f"its metadata says {last - first}; run `acot validate` on {root}"
                    )
                out[first:last] = picked
        out.flush()
        del out
        tmp.replace(cache_dir / f"{key}.npy")


def _decode(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Every frame of a video file in presentation order: times [n] (s), frames [n, h, w, 3] uint8."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        times, frames = [], []
        for frame in container.decode(stream):
            times.append(float(frame.pts * stream.time_base))
            frames.append(frame.to_ndarray(format="rgb24"))
    order = np.argsort(times)
    return np.asarray(times)[order], np.stack(frames)[order]
