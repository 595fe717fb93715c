"""Raw robomimic/LIBERO HDF5 demos -> one LeRobot v3.0 dataset, written with lerobot's own writer.

Each raw file is converted into a shard dataset by its own Ray task (files are independent, and video encoding
is the bulk of the cost); the shards are then merged with lerobot's ``aggregate_datasets``. Everything is built
under a temporary directory beside the output and renamed into place at the end, so a crash never leaves a
half-written dataset where later stages would find it.

Per-benchmark differences live in the ``DatasetSpec`` (``acot.data.spec``): which raw keys are cameras, which
are concatenated into ``observation.state`` (and ``observation.environment_state``), image fixes (LIBERO stores images upside down), image size, fps.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from acot.data.images import fix_images
from acot.data.raw_hdf5 import read_demo_file
from acot.data.spec import ACTION, ENV_STATE, IMAGE_PREFIX, STATE, DatasetSpec

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ConvertConfig:
    repo_id: str = "local/dataset"
    workers: int = 2  # parallel Ray tasks (one raw file each); 1 converts in-process
    # Camera video encoding (LeRobot's defaults: libsvtav1, yuv420p, crf 30). At 64 px those move a 4x4 px
    # object's centroid by a good fraction of a pixel and halve its colour resolution, so configs/config.yaml
    # stores H.264 4:4:4 at crf 0 (lossless up to the RGB->YUV rounding, for several times the bytes; the
    # measured shift and frame sizes: docs/data.md, docs/experiments/sim-log.md).
    video_codec: str = "libsvtav1"
    pix_fmt: str = "yuv420p"
    crf: int | None = 30  # None: the codec's default
    overwrite: bool = False

    def __post_init__(self):
        if self.workers < 1:
            raise ValueError(f"convert.workers must be >= 1, got {self.workers}")
        if self.crf is not None and not 0 <= self.crf <= 63:
            raise ValueError(
                f"convert.crf must be in [0, 63] (lower is better quality) or null, got {self.crf}"
            )
        if "/" not in self.repo_id:
            raise ValueError(f"repo_id must look like 'owner/name', got {self.repo_id!r}")


def lerobot_features(spec: DatasetSpec, state_dim: int | None) -> dict:
    h, w = spec.image_size
    features = {
        key: {"dtype": "video", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
        for key in spec.features.image_features
    }
    if state_dim:
        features[STATE] = {"dtype": "float32", "shape": (state_dim,), "names": None}
    if spec.features.env_state_keys:
        features[ENV_STATE] = {"dtype": "float32", "shape": (spec.features.env_state_dim,), "names": None}
    features[ACTION] = {"dtype": "float32", "shape": (spec.action_space.dim,), "names": None}
    return features


def episode_frames(
    obs: dict[str, np.ndarray], actions: np.ndarray, spec: DatasetSpec, where: str
) -> dict[str, np.ndarray]:
    """Map one raw episode to LeRobot feature arrays (all [T, ...]); ``where`` names it in errors."""
    fm = spec.features
    missing = [k for k in (*fm.cameras, *fm.state_keys, *fm.env_state_keys) if k not in obs]
    if missing:
        raise ValueError(
            f"{where}: raw obs key {missing[0]!r} is missing (have {sorted(obs)}); fix the benchmark's "
            "spec.features mapping (cameras / state_keys / env_state_keys) or the raw file"
        )
    if actions.ndim != 2 or actions.shape[1] != spec.action_space.dim:
        raise ValueError(
            f"{where}: actions have shape {actions.shape}, expected [T, {spec.action_space.dim}]"
        )
    out = {IMAGE_PREFIX + cam: fix_images(obs[raw], spec) for raw, cam in spec.features.cameras.items()}
    if fm.state_keys:
        out[STATE] = _concat(obs, fm.state_keys, len(actions))
    if fm.env_state_keys:
        env = _concat(obs, fm.env_state_keys, len(actions))
        if env.shape[1] > fm.env_state_dim:
            raise ValueError(
                f"{where}: {list(fm.env_state_keys)} concatenate to {env.shape[1]} values, more than "
                f"features.env_state_dim={fm.env_state_dim}; raise env_state_dim to at least {env.shape[1]}"
            )
        out[ENV_STATE] = np.pad(env, ((0, 0), (0, fm.env_state_dim - env.shape[1])))
    out[ACTION] = actions.astype(np.float32)
    lengths = {k: len(v) for k, v in out.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"{where}: modalities have different lengths {lengths}")
    return out


def _concat(obs: dict[str, np.ndarray], keys: tuple[str, ...], n: int) -> np.ndarray:
    return np.concatenate([np.asarray(obs[k], np.float32).reshape(n, -1) for k in keys], axis=1)


def _trim(frames: dict[str, np.ndarray], spec: DatasetSpec) -> tuple[dict[str, np.ndarray], int]:
    from acot.data.qa import idle_tail_start

    start = idle_tail_start(
        frames[ACTION], frames.get(STATE), spec.qa.idle_motion_eps, spec.qa.idle_tail_frames
    )
    if start is None:
        return frames, 0
    keep = max(start, spec.min_episode_length)
    return {k: v[:keep] for k, v in frames.items()}, len(frames[ACTION]) - keep


def iter_file_episodes(path: Path, spec: DatasetSpec) -> Iterator[tuple[str, dict[str, np.ndarray]]]:
    demo_file = read_demo_file(path, task_attr=spec.features.task_attr)
    for episode in demo_file.episodes():
        where = f"{path.name}:{episode.name}"
        yield demo_file.language_instruction, episode_frames(episode.obs, episode.actions, spec, where)


def convert_file(path: Path, shard_root: Path, spec: DatasetSpec, cfg: ConvertConfig) -> dict:
    """One raw HDF5 file -> one LeRobot dataset at ``shard_root``. Returns counts."""
    from lerobot.configs.video import RGBEncoderConfig
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset, counts = None, {"file": path.name, "episodes": 0, "frames": 0, "trimmed_frames": 0, "tasks": {}}
    for task, frames in iter_file_episodes(path, spec):
        if spec.trim_idle_tail:
            frames, trimmed = _trim(frames, spec)
            counts["trimmed_frames"] += trimmed
        if dataset is None:
            state_dim = frames[STATE].shape[1] if STATE in frames else None
            dataset = LeRobotDataset.create(
                cfg.repo_id,
                fps=spec.fps,
                features=lerobot_features(spec, state_dim),
                root=shard_root,
                use_videos=True,
                rgb_encoder=RGBEncoderConfig(vcodec=cfg.video_codec, pix_fmt=cfg.pix_fmt, crf=cfg.crf),
                video_backend="pyav",
            )
        for t in range(len(frames[ACTION])):
            dataset.add_frame({k: v[t] for k, v in frames.items()} | {"task": task})
        dataset.save_episode(parallel_encoding=False)  # Ray already parallelises across files
        counts["episodes"] += 1
        counts["frames"] += len(frames[ACTION])
        counts["tasks"][task] = counts["tasks"].get(task, 0) + 1
    if dataset is None:
        raise ValueError(f"{path} holds no demos")
    dataset.finalize()
    return counts


def convert(input_dir: Path, output_root: Path, spec: DatasetSpec, cfg: ConvertConfig) -> dict:
    """Convert every ``*.hdf5`` under ``input_dir`` (sorted by name) into one LeRobot dataset at ``output_root``."""
    input_dir, output_root = Path(input_dir), Path(output_root)
    files = sorted(input_dir.glob("*.hdf5")) if input_dir.is_dir() else [input_dir]
    if not files or not files[0].exists():
        raise ValueError(f"no .hdf5 files found at {input_dir}")
    if cfg.video_codec == "libsvtav1" and min(spec.image_size) < 32:
        raise ValueError(
            f"image_size {spec.image_size} is too small for libsvtav1 (the encoder crashes below 32 px); "
            "use image_size >= 32 or convert.video_codec=h264"
        )
    if output_root.exists():
        if not cfg.overwrite:
            raise ValueError(f"{output_root} exists; remove it or pass convert.overwrite=true")
        shutil.rmtree(output_root)
    work = output_root.with_name(output_root.name + ".partial")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    shard_roots = [work / f"shard-{i:04d}" for i in range(len(files))]
    try:
        results = _run_all(files, shard_roots, spec, cfg)
        final = work / "dataset"
        if len(files) == 1:
            shard_roots[0].rename(final)
        else:
            from lerobot.datasets.aggregate import aggregate_datasets

            aggregate_datasets([cfg.repo_id] * len(files), cfg.repo_id, roots=shard_roots, aggr_root=final)
        final.rename(output_root)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    tasks: dict[str, int] = {}
    for r in results:
        for task, n in r["tasks"].items():
            tasks[task] = tasks.get(task, 0) + n
    return {
        "output": str(output_root),
        "files": len(files),
        "episodes": sum(r["episodes"] for r in results),
        "frames": sum(r["frames"] for r in results),
        "trimmed_frames": sum(r["trimmed_frames"] for r in results),
        "episodes_per_task": tasks,
    }


def _run_all(files: list[Path], shard_roots: list[Path], spec: DatasetSpec, cfg: ConvertConfig) -> list[dict]:
    bar = tqdm(total=len(files), desc="convert", unit="file")
    if cfg.workers == 1 or len(files) == 1:
        results = []
        for f, r in zip(files, shard_roots):
            results.append(convert_file(f, r, spec, cfg))
            bar.update()
        bar.close()
        return results

    import ray

    started_ray = not ray.is_initialized()
    if started_ray:  # "local": never attach to a cluster named by RAY_ADDRESS by accident
        ray.init(address="local", num_cpus=cfg.workers, include_dashboard=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(convert_file)
        pending = {task.remote(f, r, spec, cfg): i for i, (f, r) in enumerate(zip(files, shard_roots))}
        results: list[dict | None] = [None] * len(files)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                results[pending.pop(ref)] = ray.get(ref)  # re-raises a worker's error here, with its message
                bar.update()
    finally:
        bar.close()
        if started_ray:
            ray.shutdown()
    return results  # type: ignore[return-value]
