"""The training input pipeline: LeRobot frames -> chunked, normalised, augmented, tokenised micro-batches.

    sampler   (frame, key) pairs: a pure function of (seed, step, micro-batch), so any layout/resume agrees
    dataset   images (frame cache or LeRobot video decode) + fine/coarse action chunks + state (+ the
              batch extras the model's conditioning trains on, e.g. the environment state), normalised
    augment   random crop 95% + rotation +-5 deg (non-wrist cameras), colour jitter (all), per-sample seeded
    collate   Observation (resize + tokenise) + targets + the flow noise/time draws of each sample, and
              the extras in one dict, ``batch["extras"]``

Every random draw of a sample is seeded by its *key*, its global position ``step * global_batch + j`` in the
training stream. That makes a run reproducible across worker counts (the global-batch invariance test) and
across restarts (the fault-injection test) without carrying iterator state in checkpoints.

Video decoding is the known bottleneck of LeRobot-based training. Datasets that fit in memory are decoded once
into a frame cache (``frame_cache.py``); larger ones go through ``LeRobotDataset`` with ``delta_timestamps``
and DataLoader worker processes. Both paths yield identical targets (tested).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset

from acot.data import lerobot_files
from acot.data.chunks import chunk_delta_timestamps, split_window, window_length
from acot.data.normalize import Normalizer
from acot.data.spec import ACTION, ENV_STATE, STATE, DatasetSpec
from acot.model.config import ModelConfig
from acot.model.flow import FlowConfig
from acot.model.observation import Observation
from acot.model.tokenizer import build_tokenizer
from acot.train.config import AugmentConfig, BatchLayout
from acot.train.frame_cache import FrameCache

# Tags separating the independent random streams drawn from one sample key.
_AUGMENT, _NOISE, _STATE_DROP = 1, 2, 3
# batch extra (ConditioningConfig.extras) -> the LeRobot feature it is read from
EXTRA_FEATURES = {"env_state": ENV_STATE}


# ---------------------------------------------------------------------------------------------------------------
# Tabular data and the episode split
# ---------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class EpisodeTable:
    """Every frame's action/state and bookkeeping, in dataset index order (a few MB even for large datasets)."""

    actions: np.ndarray  # [N, a] float32
    state: np.ndarray | None  # [N, s] float32
    env_state: np.ndarray | None  # [N, e] float32, observation.environment_state where the dataset has it
    episode_index: np.ndarray  # [N] int64
    episode_end: np.ndarray  # [N] int64, one past the last dataset index of the frame's episode
    task_index: np.ndarray  # [N] int64
    tasks: dict[int, str]

    @classmethod
    def load(cls, root: Path) -> EpisodeTable:
        frames = lerobot_files.load_frames(root, [ACTION, STATE, ENV_STATE])
        if "index" in frames:
            frames = frames.sort_values("index", ignore_index=True)
        actions = np.stack(frames[ACTION].to_numpy()).astype(np.float32)
        state, env_state = (
            np.stack(frames[key].to_numpy()).astype(np.float32) if key in frames else None
            for key in (STATE, ENV_STATE)
        )
        episode = frames["episode_index"].to_numpy(np.int64)
        starts = np.flatnonzero(np.r_[True, episode[1:] != episode[:-1]])
        ends = np.r_[starts[1:], len(episode)]
        episode_end = np.repeat(ends, ends - starts)
        tasks = pd.read_parquet(Path(root) / "meta" / "tasks.parquet")
        return cls(
            actions=actions,
            state=state,
            env_state=env_state,
            episode_index=episode,
            episode_end=episode_end,
            task_index=frames["task_index"].to_numpy(np.int64),
            tasks={int(i): str(text) for text, i in tasks["task_index"].items()},
        )

    def __len__(self) -> int:
        return len(self.actions)

    def episode_start(self) -> np.ndarray:
        """[N] int64: the dataset index of the first frame of each frame's episode."""
        index = np.arange(len(self))
        first = np.r_[True, self.episode_index[1:] != self.episode_index[:-1]]
        return np.maximum.accumulate(np.where(first, index, 0))

    def window(self, index: int, length: int) -> tuple[np.ndarray, np.ndarray]:
        """a[t : t + length] with LeRobot's padding (the episode's last action repeated, flagged)."""
        idx = index + np.arange(length)
        is_pad = idx >= self.episode_end[index]
        return self.actions[np.minimum(idx, self.episode_end[index] - 1)], is_pad


def split_episodes(episodes: np.ndarray, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(train, val) episode ids; the held-out set is a seeded random ``val_fraction`` (at least one if > 0)."""
    episodes = np.unique(episodes)
    n_val = 0 if val_fraction == 0 else max(1, round(len(episodes) * val_fraction))
    if n_val >= len(episodes):
        raise ValueError(
            f"train.data.val_fraction={val_fraction} holds out all {len(episodes)} episodes; lower it"
        )
    val = np.sort(np.random.default_rng([seed, 7]).choice(episodes, n_val, replace=False))
    return np.setdiff1d(episodes, val), val


# ---------------------------------------------------------------------------------------------------------------
# Sampling: which frames a rank's micro-batches hold, and their keys
# ---------------------------------------------------------------------------------------------------------------


class StepSampler:
    """Micro-batches of ``(frame, key)`` for one rank, from ``start_step`` to ``steps``.

    The training stream is epoch after epoch of ``len(frames)`` seeded draws; step ``s`` owns stream positions
    ``[s * B, (s + 1) * B)`` and micro-batch ``m`` of ``layout`` a contiguous slice of them. An epoch is a
    permutation of ``frames``, or, given ``weights`` (one per frame), that many draws with replacement in
    proportion to them (``task_weights`` makes the per-task-equal ones).
    """

    def __init__(
        self,
        frames: np.ndarray,
        layout: BatchLayout,
        rank: int,
        seed: int,
        start_step: int,
        steps: int,
        weights: np.ndarray | None = None,
    ):
        if len(frames) == 0:
            raise ValueError("no training frames: the dataset is empty or every episode is held out")
        if weights is not None:
            assert weights.shape == frames.shape and (weights >= 0).all() and weights.sum() > 0
            weights = weights / weights.sum()
        self.frames, self.layout, self.rank, self.weights = frames, layout, rank, weights
        self.seed, self.start_step, self.steps = seed, start_step, steps
        self._epoch, self._perm = -1, frames

    def _frame(self, position: int) -> int:
        epoch, offset = divmod(position, len(self.frames))
        if epoch != self._epoch:
            self._epoch = epoch
            rng = np.random.default_rng([self.seed, epoch])
            if self.weights is None:
                self._perm = self.frames[rng.permutation(len(self.frames))]
            else:
                self._perm = rng.choice(self.frames, size=len(self.frames), p=self.weights)
        return int(self._perm[offset])

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        lay = self.layout
        for step in range(self.start_step, self.steps):
            for a in range(lay.accumulation):
                first = step * lay.global_batch + lay.micro_index(self.rank, a) * lay.micro
                yield [(self._frame(p), p) for p in range(first, first + lay.micro)]

    def __len__(self) -> int:
        return (self.steps - self.start_step) * self.layout.accumulation


def task_weights(task_index: np.ndarray) -> np.ndarray:
    """Per-frame sampling weights giving every task the same total: 1 / (its number of frames)."""
    _, inverse, counts = np.unique(task_index, return_inverse=True, return_counts=True)
    return 1.0 / counts[inverse]


# ---------------------------------------------------------------------------------------------------------------
# Augmentation
# ---------------------------------------------------------------------------------------------------------------


def augment_image(
    image: torch.Tensor, cfg: AugmentConfig, rng: np.random.Generator, geometric: bool
) -> torch.Tensor:
    """[3, h, w] float in [0, 1] -> the same shape. One affine resample does crop + resize back + rotation."""
    if geometric and (cfg.crop_scale < 1 or cfg.max_rotation_deg > 0):
        s = cfg.crop_scale
        angle = np.deg2rad(rng.uniform(-cfg.max_rotation_deg, cfg.max_rotation_deg))
        tx, ty = rng.uniform(-(1 - s), 1 - s, size=2)  # crop centre, normalised coords: stays inside
        cos, sin = s * np.cos(angle), s * np.sin(angle)
        theta = torch.tensor([[[cos, -sin, tx], [sin, cos, ty]]], dtype=torch.float32)
        grid = F.affine_grid(theta, [1, *image.shape], align_corners=False)
        image = F.grid_sample(image[None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[
            0
        ]
    b, c, sat = (rng.uniform(1 - x, 1 + x) for x in (cfg.brightness, cfg.contrast, cfg.saturation))
    image = image * b
    gray = (0.299 * image[0] + 0.587 * image[1] + 0.114 * image[2])[None]  # [1, h, w] luma
    image = (image - gray.mean()) * c + gray.mean()
    gray = (0.299 * image[0] + 0.587 * image[1] + 0.114 * image[2])[None]
    return (gray + (image - gray) * sat).clamp(0.0, 1.0)


# ---------------------------------------------------------------------------------------------------------------
# The dataset
# ---------------------------------------------------------------------------------------------------------------


def check_extras(model: ModelConfig, root: Path, widths: dict[str, int | None], in_stats: set[str]) -> None:
    """The batch extras the model's conditioning trains on must be features of the dataset at ``root``
    (``widths``: extra -> its width there, None when absent) and entries of its statistics (``in_stats``).
    Called by ChunkDataset and, before Ray starts, by `acot train`."""
    for name, want in model.conditioning.extras.items():
        feature, got = EXTRA_FEATURES[name], widths.get(name)
        if got is None:
            raise ValueError(
                f"model.conditioning.kind={model.conditioning.kind} trains on {feature}, which {root} lacks: "
                "re-collect/convert it with the benchmark's spec.features.env_state_keys (sim: [object_offsets]) "
                "and recompute the stats, or train without it: recipe=sim_plain (or model.conditioning.kind=none)"
            )
        if name not in in_stats:
            raise ValueError(
                f"the normalisation statistics have no {name} entry; recompute them with `acot stats` on "
                f"{root} (it includes {feature} when the dataset has it)"
            )
        if got != want:
            raise ValueError(
                f"{feature} of {root} has {got} dims but the model expects {want} "
                f"(model.conditioning.env_state_dim); the benchmark's spec.features.env_state_dim must be {got}"
            )


class ChunkDataset(Dataset):
    """Item ``(frame, key)`` -> one normalised training sample (images float [3, h, w] in [0, 1])."""

    def __init__(
        self,
        root: Path,
        spec: DatasetSpec,
        model: ModelConfig,
        normalizer: Normalizer,
        table: EpisodeTable,
        *,
        frame_cache: FrameCache | None,
        augment: AugmentConfig | None,
        seed: int,
        state_dropout: float = 0.0,
    ):
        if state_dropout > 0 and model.state_mode == "discrete":  # (state_mode none: nothing to drop)
            raise ValueError(
                f"train.data.state_dropout={state_dropout} masks the continuous state token, but "
                f"model.state_mode='discrete' writes the state into the prompt; use state_mode=continuous or "
                f"train.data.state_dropout=0"
            )
        if (model.action_horizon, model.ref_horizon) != (spec.chunk.action_horizon, spec.chunk.ref_horizon):
            raise ValueError(
                f"model horizons H={model.action_horizon}, H_ref={model.ref_horizon} differ from the benchmark's "
                f"chunk spec H={spec.chunk.action_horizon}, H_ref={spec.chunk.ref_horizon}; set "
                f"model.action_horizon / model.ref_horizon to match"
            )
        if table.actions.shape[1] > model.action_dim:
            raise ValueError(
                f"the dataset's actions have {table.actions.shape[1]} dims, more than model.action_dim="
                f"{model.action_dim}; raise model.action_dim"
            )
        widths = {"env_state": None if table.env_state is None else table.env_state.shape[1]}
        check_extras(model, root, widths, set(normalizer.offset))
        self.root, self.spec, self.model, self.normalizer = Path(root), spec, model, normalizer
        self.table, self.cache, self.augment, self.seed = table, frame_cache, augment, seed
        self.state_dropout = state_dropout
        self.cameras = [k for k in model.image_keys if k in spec.features.image_features]
        self._lerobot = None  # opened lazily, in the worker process that decodes

    def __len__(self) -> int:
        return len(self.table)

    def _decoded(self, index: int) -> dict:
        if self._lerobot is None:
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            self._lerobot = LeRobotDataset(
                "local/train",
                root=self.root,
                delta_timestamps=chunk_delta_timestamps(self.spec.chunk, self.spec.fps),
            )
        return self._lerobot[index]

    def __getitem__(self, item: tuple[int, int]) -> dict:
        index, key = item
        if self.cache is not None:
            images = {
                cam: torch.from_numpy(np.array(self.cache[cam][index])).permute(2, 0, 1)
                for cam in self.cameras
            }  # uint8 [3, h, w]
            window, is_pad = self.table.window(index, window_length(self.spec.chunk))
            window, is_pad = torch.from_numpy(window), torch.from_numpy(is_pad)
        else:
            item_ = self._decoded(index)
            images = {cam: item_[cam] for cam in self.cameras}  # float [3, h, w] in [0, 1]
            window, is_pad = item_[ACTION], item_[f"{ACTION}_is_pad"]
        rng = np.random.default_rng([self.seed, key, _AUGMENT])
        sample = {"task": self.table.tasks[int(self.table.task_index[index])], "key": key}
        for cam, image in images.items():
            image = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
            if self.augment is not None and self.augment.enabled:
                geometric = not any(tag in cam for tag in self.augment.no_geometric)
                image = augment_image(image, self.augment, rng, geometric)
            sample[cam] = image
        if self.table.state is not None:
            sample[STATE] = self.normalizer.normalize("state", torch.from_numpy(self.table.state[index]))
            if self.state_dropout > 0:  # own stream: the augmentation draws stay those of a run without it
                keep = np.random.default_rng([self.seed, key, _STATE_DROP]).random() >= self.state_dropout
                sample[f"{STATE}_mask"] = torch.tensor(bool(keep))
        for name in self.model.conditioning.extras:  # (only env_state so far: EpisodeTable's column)
            sample[name] = self.normalizer.normalize(name, torch.from_numpy(self.table.env_state[index]))
        chunks = split_window(window.float(), is_pad.bool(), self.spec.chunk)
        pad = self.model.action_dim - window.shape[-1]  # zero action dims up to the model's width
        for name in ("actions", "coarse_actions"):
            sample[name] = F.pad(self.normalizer.normalize(name, chunks[name]), (0, pad))
        sample["action_is_pad"], sample["coarse_is_pad"] = chunks["action_is_pad"], chunks["coarse_is_pad"]
        return sample


# ---------------------------------------------------------------------------------------------------------------
# Collation: Observation + targets + flow draws
# ---------------------------------------------------------------------------------------------------------------


def flow_draws(keys: Sequence[int], seed: int, model: ModelConfig, draws: int) -> dict[str, torch.Tensor]:
    """Noise and flow time of each sample's ``draws`` draws, observation-major as compute_loss expects, and
    the standard-normal draws of the conditioning (ConditioningConfig.draws, one per observation): keyed by
    the sample, so resume and the worker count leave every draw as it was."""
    flow: FlowConfig = model.flow
    extra_widths = model.conditioning.draws
    noise, coarse, time = [], [], []
    extra: dict[str, list[np.ndarray]] = {name: [] for name in extra_widths}
    for key in keys:
        rng = np.random.default_rng([seed, int(key), _NOISE])
        noise.append(rng.standard_normal((draws, model.action_horizon, model.action_dim), dtype=np.float32))
        coarse.append(rng.standard_normal((draws, model.ref_horizon, model.action_dim), dtype=np.float32))
        t = rng.beta(flow.time_beta_alpha, flow.time_beta_beta, draws) * flow.time_scale + flow.time_offset
        time.append(t.astype(np.float32))
        for name, width in extra_widths.items():  # drawn last, so the flow draws are the same without them
            extra[name].append(rng.standard_normal((1, width), dtype=np.float32))
    return {
        "noise": torch.from_numpy(np.concatenate(noise)),  # [b * draws, H, a]
        "coarse_noise": torch.from_numpy(np.concatenate(coarse)),  # [b * draws, H_ref, a]
        "time": torch.from_numpy(np.concatenate(time)),  # [b * draws]
        "extras": {name: torch.from_numpy(np.concatenate(v)) for name, v in extra.items()},  # [b, f]
    }


TARGET_KEYS = ("actions", "action_is_pad", "coarse_actions", "coarse_is_pad")


class Collate:
    """List of samples -> {"obs": Observation, targets, masks, flow draws, "extras", "key"} (runs in loader
    workers)."""

    def __init__(self, model: ModelConfig, seed: int, noise_draws: int):
        self.model, self.seed, self.noise_draws = model, seed, noise_draws
        self.tokenizer = build_tokenizer(model.tokenizer)

    def __call__(self, samples: list[dict]) -> dict:
        batch = torch.utils.data.default_collate(samples)
        obs = Observation.from_batch(batch, self.model, self.tokenizer)
        draws = flow_draws(batch["key"].tolist(), self.seed, self.model, self.noise_draws)
        extras = {name: batch[name] for name in self.model.conditioning.extras}
        return {
            "obs": obs,
            **{k: batch[k] for k in TARGET_KEYS},
            **draws,
            "extras": {**extras, **draws["extras"]},
            "key": batch["key"],
        }


def make_loader(
    dataset: ChunkDataset, sampler: StepSampler | Sequence, collate: Collate, workers: int
) -> DataLoader:
    return DataLoader(
        dataset,
        batch_sampler=sampler,
        collate_fn=collate,
        num_workers=workers,
        prefetch_factor=4 if workers else None,
        persistent_workers=False,
    )


def validation_picks(val_frames: np.ndarray, count: int) -> np.ndarray:
    """``count`` fixed validation frames, spread evenly over the held-out episodes (the same on every rank)."""
    if len(val_frames) == 0 or count == 0:
        return np.zeros(0, np.int64)
    return val_frames[np.linspace(0, len(val_frames) - 1, min(count, len(val_frames))).round().astype(int)]


def validation_batches(picks: np.ndarray, micro: int, rank: int, world: int) -> list[list]:
    """This rank's share of the validation picks, as micro-batches of ``(frame, key)``."""
    items = [(int(f), i) for i, f in enumerate(picks)][rank::world]
    return [items[i : i + micro] for i in range(0, len(items), micro)]


def camera_partners(picks: np.ndarray, table: EpisodeTable) -> dict[int, int]:
    """For each picked frame, the pick that lends it its images for ``val/camera_reliance``: one of the same
    task from another episode, nearest in episode progress, so the swap changes where the objects are and
    nothing else (else a pick of another episode, else the frame itself: reliance 0 for that frame)."""
    index, start = np.arange(len(table)), table.episode_start()
    progress = (index - start) / np.maximum(table.episode_end - start, 1)
    partners = {}
    for f in map(int, picks):
        others = picks[table.episode_index[picks] != table.episode_index[f]]
        same_task = others[table.task_index[others] == table.task_index[f]]
        pool = same_task if len(same_task) else others
        partners[f] = int(pool[np.argmin(np.abs(progress[pool] - progress[f]))]) if len(pool) else f
    return partners
