"""Typed configuration of a training run: optimisation, data pipeline, checkpoints, Ray, tracking.

Frozen dataclasses validated in ``__post_init__``; ``acot.configs.from_dict`` builds them from plain dicts (the
Hydra ``train`` / ``ray`` / ``mlflow`` nodes). Defaults follow the official ACoT recipe (AdamW 0.9/0.95, eps 1e-8,
wd 1e-10, clip 1.0, 10k warmup to 5e-5 then constant, EMA 0.999, global batch 128); a recipe
(``configs/recipe/*.yaml``, e.g. the embedded CPU one, ``sim_plain``) overrides what it needs.

The batch arithmetic lives here because it is where users get it wrong: the *global* batch is the config's value
for any number of workers, each worker takes ``global / workers`` samples per step, split into
``accumulation`` equal micro-batches of at most ``micro_batch_size``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

Schedule = Literal["constant", "cosine"]
TaskSampling = Literal["frames", "tasks"]
Precision = Literal["auto", "float32", "bfloat16"]
Parallel = Literal["ddp", "fsdp2"]
Placement = Literal["pack", "spread", "strict_pack", "strict_spread"]


def _positive(owner: str, **values: float) -> None:
    for name, value in values.items():
        if not value > 0:
            raise ValueError(f"{owner}.{name} must be positive, got {value!r}")


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 5e-5  # peak learning rate (after warmup)
    betas: tuple[float, float] = (0.9, 0.95)
    eps: float = 1e-8
    weight_decay: float = 1e-10
    clip_grad_norm: float = 1.0
    schedule: Schedule = "constant"  # official: linear warmup then constant
    warmup_steps: int = 10_000
    min_lr_ratio: float = 0.1  # cosine: final lr = min_lr_ratio * lr

    def __post_init__(self):
        if self.schedule not in ("constant", "cosine"):
            raise ValueError(f"train.optim.schedule={self.schedule!r}; use 'constant' or 'cosine'")
        _positive("train.optim", lr=self.lr, eps=self.eps, clip_grad_norm=self.clip_grad_norm)
        object.__setattr__(self, "betas", tuple(float(b) for b in self.betas))
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            raise ValueError(f"train.optim.betas must be two values in [0, 1), got {self.betas}")
        if self.weight_decay < 0 or self.warmup_steps < 0:
            raise ValueError("train.optim.weight_decay and warmup_steps must be >= 0")
        if not 0 <= self.min_lr_ratio <= 1:
            raise ValueError(f"train.optim.min_lr_ratio must be in [0, 1], got {self.min_lr_ratio}")


@dataclass(frozen=True)
class AugmentConfig:
    """Image augmentation of the official recipe: crop + rotation on non-wrist cameras, colour jitter on all."""

    enabled: bool = True
    crop_scale: float = 0.95  # side of the random crop as a fraction of the image, resized back
    max_rotation_deg: float = 5.0
    brightness: float = 0.3  # multiplicative factor drawn from [1 - x, 1 + x]
    contrast: float = 0.4
    saturation: float = 0.5
    no_geometric: tuple[str, ...] = ("wrist",)  # cameras whose key contains one of these: colour jitter only

    def __post_init__(self):
        if not 0 < self.crop_scale <= 1:
            raise ValueError(f"train.data.augment.crop_scale must be in (0, 1], got {self.crop_scale}")
        for name in ("max_rotation_deg", "brightness", "contrast", "saturation"):
            if getattr(self, name) < 0:
                raise ValueError(f"train.data.augment.{name} must be >= 0")
        object.__setattr__(self, "no_geometric", tuple(self.no_geometric))


@dataclass(frozen=True)
class DataConfig:
    val_fraction: float = 0.1  # of the episodes, held out for validation (chosen by the train seed)
    val_samples: int = 64  # fixed validation frames (evenly spread over the held-out episodes)
    loader_workers: int = 1  # DataLoader processes per training worker (0: in the training process)
    frame_cache: bool | None = None  # decode every video once into memory; None: when it fits cache_max_gib
    cache_max_gib: float = 4.0
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    # Fraction of training samples whose state token is masked out. A policy that sees the robot's own pose
    # learns to copy it and ignores the cameras (measured on `sim`: shuffling the images across a batch left
    # its held-out error unchanged, docs/experiments/sim-log.md), so part of the batch must be solved from the
    # images alone.
    state_dropout: float = 0.0
    # What each training sample is drawn uniformly over: `frames` (a task's share of the batch is its share of
    # the frames, so long tasks dominate) or `tasks` (each task an equal share, its frames uniform within).
    task_sampling: TaskSampling = "frames"

    def __post_init__(self):
        if self.task_sampling not in ("frames", "tasks"):
            raise ValueError(
                f"train.data.task_sampling={self.task_sampling!r}; use 'frames' (uniform over frames) or "
                "'tasks' (an equal share per task)"
            )
        if not 0 <= self.state_dropout < 1:
            raise ValueError(f"train.data.state_dropout must be in [0, 1), got {self.state_dropout}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"train.data.val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.val_samples < 0 or self.loader_workers < 0:
            raise ValueError("train.data.val_samples and loader_workers must be >= 0")
        _positive("train.data", cache_max_gib=self.cache_max_gib)


@dataclass(frozen=True)
class CheckpointConfig:
    every: int = 1000  # steps between checkpoints (one is always written at the end)
    keep_last: int = 2
    # The run directory holds checkpoints of another configuration: `refuse` (resuming would mix two
    # experiments), or `restart`: clear the directory's training state and train afresh (the DVC stage's
    # choice: a changed param is a new experiment, whose predecessor's policy DVC has cached)
    on_mismatch: str = "refuse"

    def __post_init__(self):
        if self.every < 1 or self.keep_last < 1:
            raise ValueError("train.checkpoint.every and keep_last must be >= 1")
        if self.on_mismatch not in ("refuse", "restart"):
            raise ValueError(f"train.checkpoint.on_mismatch={self.on_mismatch!r}; use refuse or restart")


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 51_000
    global_batch_size: int = 128
    micro_batch_size: int | None = None  # most samples per forward pass; None: no gradient accumulation
    seed: int = 0
    noise_draws: int = 1  # flow-time/noise draws per observation per step, sharing one prefix pass
    ema_decay: float | None = 0.999  # None: no EMA (export the raw weights)
    precision: Precision = "auto"  # auto: bf16 autocast on GPU, fp32 on CPU
    log_every: int = 50
    eval_every: int = 500  # validation loss + open-loop MSE / gripper accuracy with the EMA weights
    sample_steps: int = 10  # Euler steps of both flows in open-loop validation
    fail_at_step: int | None = None  # fault injection: rank 0 raises once when it reaches this step
    optim: OptimConfig = field(default_factory=OptimConfig)
    data: DataConfig = field(default_factory=DataConfig)
    checkpoint: CheckpointConfig = field(default_factory=CheckpointConfig)

    def __post_init__(self):
        for name in ("steps", "global_batch_size", "noise_draws", "log_every", "eval_every", "sample_steps"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise ValueError(f"train.{name} must be a positive integer, got {getattr(self, name)!r}")
        if self.micro_batch_size is not None and self.micro_batch_size < 1:
            raise ValueError("train.micro_batch_size must be >= 1 or null")
        if self.ema_decay is not None and not 0 < self.ema_decay < 1:
            raise ValueError(f"train.ema_decay must be in (0, 1) or null, got {self.ema_decay}")
        if self.precision not in ("auto", "float32", "bfloat16"):
            raise ValueError(f"train.precision={self.precision!r}; use auto, float32 or bfloat16")
        if self.fail_at_step is not None and not 0 < self.fail_at_step <= self.steps:
            raise ValueError(
                f"train.fail_at_step={self.fail_at_step} must be in [1, train.steps={self.steps}]"
            )

    def batch_layout(self, world_size: int) -> BatchLayout:
        return BatchLayout.derive(self.global_batch_size, world_size, self.micro_batch_size)


@dataclass(frozen=True)
class BatchLayout:
    """How one optimizer step's global batch is cut: ``world * accumulation`` micro-batches of ``micro``.

    Micro-batch ``m = rank * accumulation + a`` holds global samples ``[m * micro, (m + 1) * micro)`` of the
    step, and its random draws are seeded by ``m``: the same samples see the same noise whatever the number of
    workers, which is what makes 1 worker x 2 accumulation steps equal 2 workers x 1.
    """

    global_batch: int
    world_size: int
    accumulation: int
    micro: int

    @classmethod
    def derive(cls, global_batch: int, world_size: int, micro_batch_size: int | None) -> BatchLayout:
        if global_batch % world_size:
            raise ValueError(
                f"train.global_batch_size={global_batch} is not divisible by ray.num_workers={world_size}; "
                f"choose a multiple of {world_size} (e.g. {math.ceil(global_batch / world_size) * world_size})"
            )
        per_worker = global_batch // world_size
        # The largest micro-batch within the cap that splits the worker's share evenly (1 always does).
        cap = min(micro_batch_size or per_worker, per_worker)
        micro = max(m for m in range(1, cap + 1) if per_worker % m == 0)
        accumulation = per_worker // micro
        return cls(global_batch, world_size, accumulation, micro)

    def micro_index(self, rank: int, a: int) -> int:
        return rank * self.accumulation + a


@dataclass(frozen=True)
class RayConfig:
    address: str | None = None  # None: a fresh local Ray (address="local"); "auto": the running cluster
    num_workers: int = 2
    use_gpu: bool = False
    cpus_per_worker: float = 1.0  # also the torch thread count of each worker
    resources_per_worker: dict[str, float] | None = None  # overrides cpus_per_worker / GPU when given
    max_failures: int = 1  # worker-group restarts (each resumes from the latest checkpoint)
    parallel: Parallel = "ddp"  # ddp, or fsdp2 (fully_shard per block) for the full preset
    # how the workers are placed on the cluster's nodes: pack (fill a node first), spread (one node each where
    # possible), or their strict forms (fail rather than deviate)
    placement: Placement = "pack"
    run_name: str | None = None  # Ray run name; None: the output directory's name

    def __post_init__(self):
        if self.num_workers < 1:
            raise ValueError(
                f"ray.num_workers must be >= 1 (Ray Train V2 has no local mode), got {self.num_workers}"
            )
        if self.max_failures < -1:
            raise ValueError("ray.max_failures must be >= 0, or -1 for unlimited restarts")
        if self.parallel not in ("ddp", "fsdp2"):
            raise ValueError(f"ray.parallel={self.parallel!r}; use ddp or fsdp2")
        if self.placement not in Placement.__args__:
            raise ValueError(f"ray.placement={self.placement!r}; use {', '.join(Placement.__args__)}")
        _positive("ray", cpus_per_worker=self.cpus_per_worker)


@dataclass(frozen=True)
class TrackingConfig:
    tracking_uri: str | None = None  # None: no MLflow tracking (the `acot train` stage always sets one)
    experiment: str | None = None  # None: one experiment per benchmark, "acot/<benchmark>"
    # Nest the run under a parent: a run id, or "dvc" for the pipeline run of this DVC invocation (one parent
    # per benchmark, code version, params.yaml and DVC experiment: the stages of one `dvc repro` share it)
    parent: str | None = None
    registry: bool = True  # `acot train` registers the policy as a version of the model "acot-<benchmark>"
    # seconds between samples of the training driver's machine (CPU / GPU utilisation, memory); null: off
    system_metrics: float | None = 10.0

    def __post_init__(self):
        if self.experiment is not None and not self.experiment.strip():
            raise ValueError("mlflow.experiment is empty; leave it null for acot/<benchmark>")
        if self.system_metrics is not None and not self.system_metrics > 0:
            raise ValueError(
                f"mlflow.system_metrics={self.system_metrics}: seconds > 0, or null to turn it off"
            )
