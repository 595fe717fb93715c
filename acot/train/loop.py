"""The training loop of one worker (rank) and the setup it needs; Ray or a plain process calls ``train``.

``train`` resumes from ``<run>/checkpoints`` when a checkpoint exists (after a worker-group restart, or when the
same command runs again), then steps until ``train.steps``: one ``train_step`` per global batch, metrics every
``log_every`` steps, EMA validation every ``eval_every``, a checkpoint every ``checkpoint.every`` and at the end.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist

from acot.configs import to_dict
from acot.data.fingerprint import fingerprint
from acot.data.normalize import Normalizer
from acot.data.spec import DatasetSpec
from acot.jsonio import write_json
from acot.model.config import ModelConfig, model_config_to_dict
from acot.model.freeze import cast_frozen
from acot.model.policy import ACoTPolicy
from acot.train import data as D
from acot.train.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from acot.train.config import BatchLayout, TrainConfig
from acot.train.ema import EMA
from acot.train.frame_cache import cache_bytes, open_frame_cache
from acot.train.resume import INIT_REPORT, check_resumable
from acot.train.schedule import build_scheduler
from acot.train.step import LOSS_KEYS, FlowLoss, TrainState, to_device, train_step
from acot.train.tracking import HistorySink, MetricSink, MlflowSink
from acot.train.validation import validation_metrics

log = logging.getLogger(__name__)
RESULT_FILE = "train_result.json"
# Called on rank 0 with (step, validation row) after each validation; True stops the run early (every rank
# stops at that step). A sweep's pruner is one (acot/sweep/pruning.py); the loop knows nothing of Optuna.
PruningHook = Callable[[int, dict[str, float]], bool]


@dataclass(frozen=True)
class TrainJob:
    """Everything a worker needs; plain data, so Ray can ship it to the workers."""

    train: TrainConfig
    model: ModelConfig
    spec: DatasetSpec
    dataset: Path
    norm_stats: dict[str, dict[str, list[float]]]  # acot.data.stats.load_stats output, as plain lists
    run_dir: Path
    parallel: str = "ddp"
    mlflow_uri: str | None = None
    mlflow_run_id: str | None = None
    pruning: PruningHook | None = None

    def resolved_config(self) -> dict[str, Any]:
        return {
            "model": model_config_to_dict(self.model),
            "train": to_dict(self.train),
            "dataset": fingerprint(self.dataset),  # its content, wherever it is checked out
        }


@dataclass(frozen=True)
class Dist:
    rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @classmethod
    def current(cls, device: torch.device) -> Dist:
        if dist.is_initialized():
            return cls(dist.get_rank(), dist.get_world_size(), device)
        return cls(0, 1, device)


class InjectedFault(RuntimeError):
    """Raised by ``train.fail_at_step`` to exercise restart-and-resume."""


class NonFiniteLoss(RuntimeError):
    """The training loss became NaN or infinite: the run has diverged (a restart would replay it)."""


def check_init(model: ModelConfig) -> None:
    """A model whose LLM is frozen must start from pretrained weights: a frozen random LLM is never intended."""
    if model.init is not None:
        from acot.model.orbax import is_orbax_checkpoint

        path = Path(model.init).expanduser()
        if not (path.is_file() or (path / "model.safetensors").is_file() or is_orbax_checkpoint(path)):
            raise ValueError(
                f"model.init={model.init}: no pi0.5 checkpoint there; give LeRobot's pi05 model.safetensors "
                "(or the directory holding it), or openpi's JAX orbax params/ directory (docs/model.md)"
            )
        from acot.model.weights import init_from_pi05

        with torch.device("meta"):  # shapes only: the same refusal the workers would meet, before Ray
            init_from_pi05(ACoTPolicy(model), path, model.init_allow, check_only=True)
        return
    frozen = [name for name in ("llm", "embedder") if getattr(model.freeze, name)]
    if frozen:
        raise ValueError(
            f"model.freeze.{frozen[0]}=true freezes the LLM, but model.init is not set: it would stay at its "
            "random initialisation. Set model.init=<a LeRobot pi05 checkpoint> (docs/model.md), or train it "
            "from scratch with model.freeze.llm=false model.freeze.embedder=false"
        )


def train(job: TrainJob, env: Dist) -> dict[str, Any]:
    cfg, run_dir = job.train, Path(job.run_dir)
    layout = cfg.batch_layout(env.world_size)
    state, counters = build_state(job, env)
    train_data, val_batches = build_data(job, env, layout, state.step)
    sinks = _sinks(job) if env.rank == 0 else []
    if counters.get("init") and state.step == 0:
        _emit(sinks, {f"init/{k}": float(v) for k, v in counters["init"].items()}, 0)
    autocast = torch.bfloat16 if _use_bf16(cfg, env) else None
    meter, start_step, t_start = _Meter(), state.step, time.perf_counter()
    batches, pruned_at = iter(train_data), None
    while state.step < cfg.steps:
        _maybe_fail(cfg, env, state.step, run_dir)
        t0 = time.perf_counter()
        micro = [to_device(next(batches), env.device) for _ in range(layout.accumulation)]
        t1 = time.perf_counter()
        metrics = train_step(state, micro, clip_grad_norm=cfg.optim.clip_grad_norm, autocast_dtype=autocast)
        if not math.isfinite(metrics["loss"]):
            raise NonFiniteLoss(
                f"loss {metrics['loss']} at step {state.step}: the run diverged (lower train.optim.lr?)"
            )
        meter.add(metrics, wait=t1 - t0, busy=time.perf_counter() - t0)
        counters["samples"] += layout.global_batch
        step = state.step
        if step % cfg.log_every == 0 or step == cfg.steps:
            counters["last"] = row = meter.reduce(env, layout.global_batch)
            _emit(sinks, row, step)
            if env.rank == 0:
                log.info(_progress(step, cfg.steps, row))
            meter = _Meter()
        if step % cfg.eval_every == 0 or step == cfg.steps:
            val = _validate(state, job, val_batches, env, autocast)
            _emit(sinks, val, step)
            if job.pruning is not None and step < cfg.steps and _pruned(job.pruning, step, val, env):
                pruned_at = step
                counters["train_seconds"] += time.perf_counter() - t_start
                break
        if step % cfg.checkpoint.every == 0 or step == cfg.steps:
            counters["train_seconds"] += time.perf_counter() - t_start
            t_start = time.perf_counter()
            _save(state, job, counters)
    trained = state.step - start_step
    result = {
        "step": state.step,
        "resumes": counters["resumes"],
        "samples": counters["samples"],
        **counters["last"],
        "train_seconds": counters["train_seconds"],
        "steps_this_attempt": trained,
        "init": counters.get("init"),
        "pruned_at_step": pruned_at,
    }
    if env.rank == 0:
        write_json(run_dir / RESULT_FILE, result)  # the driver reads it after the workers exit
    return result


# ---------------------------------------------------------------------------------------------------------------
# Setup
# ---------------------------------------------------------------------------------------------------------------


def build_state(job: TrainJob, env: Dist) -> tuple[TrainState, dict[str, Any]]:
    """Policy (seeded, identical on every rank), DDP/FSDP2 wrapping, AdamW, schedule, EMA; resumed if possible."""
    cfg = job.train
    torch.manual_seed(cfg.seed)
    policy = ACoTPolicy(job.model)
    counters: dict[str, Any] = {"resumes": 0, "samples": 0, "train_seconds": 0.0, "last": {}}
    latest = latest_checkpoint(Path(job.run_dir) / "checkpoints")
    if job.model.init is not None and latest is None:  # a resumed run restores its own weights instead
        counters["init"] = _init_from_pi05(policy, job, env)
    policy = policy.to(env.device)
    if env.device.type == "cuda":
        cast_frozen(policy, getattr(torch, job.model.freeze.frozen_dtype))
    loss_fn: torch.nn.Module = FlowLoss(policy, cfg.noise_draws)
    if job.parallel == "fsdp2":
        loss_fn = _fully_shard(policy, loss_fn)
    elif dist.is_initialized():
        device_ids = [env.device.index] if env.device.type == "cuda" else None
        loss_fn = torch.nn.parallel.DistributedDataParallel(loss_fn, device_ids=device_ids)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    o = cfg.optim
    # Fused AdamW: one kernel over all parameters instead of ~10 ops per tensor (a noticeable share of a
    # small-preset CPU step otherwise, docs/performance.md); FSDP2's DTensor shards keep the default foreach
    # implementation.
    optimizer = torch.optim.AdamW(
        trainable,
        lr=o.lr,
        betas=o.betas,
        eps=o.eps,
        weight_decay=o.weight_decay,
        fused=None if job.parallel == "fsdp2" else True,
    )
    scheduler = build_scheduler(optimizer, o, cfg.steps)
    ema = EMA(policy, cfg.ema_decay) if cfg.ema_decay is not None else None
    state = TrainState(policy, loss_fn, optimizer, scheduler, ema)
    if latest is not None:
        saved = load_checkpoint(latest, policy=policy, optimizer=optimizer, scheduler=scheduler, ema=ema)
        check_resumable(saved["config"], job.resolved_config(), latest)
        state.step = saved["step"]
        counters = {**saved["counters"], "resumes": saved["counters"]["resumes"] + 1}
        if env.rank == 0:
            log.info("resumed from %s (step %d, resume #%d)", latest, state.step, counters["resumes"])
    return state, counters


def _init_from_pi05(policy: ACoTPolicy, job: TrainJob, env: Dist) -> dict[str, int]:
    """Load model.init into the policy (every rank reads the memory-mapped file itself: no broadcast of 3B
    weights through the process group); rank 0 writes the full mapping report. -> its counts."""
    from acot.model.weights import init_from_pi05

    report = init_from_pi05(policy, job.model.init, job.model.init_allow)
    if env.rank == 0:
        write_json(Path(job.run_dir) / INIT_REPORT, {"checkpoint": str(job.model.init), **report.as_dict()})
        log.info("model.init %s: %s", job.model.init, report.summary())
    return report.as_dict()["counts"]


def _fully_shard(policy: ACoTPolicy, loss_fn: torch.nn.Module) -> torch.nn.Module:
    """FSDP2: shard every repeated block that runs through its own forward (SigLIP layers; Gemma layers are
    driven piecewise by the shared-attention decoder, so they stay in the root unit), then the policy."""
    from torch.distributed.fsdp import fully_shard, register_fsdp_forward_method

    for module in policy.modules():
        if isinstance(module, torch.nn.ModuleList):
            for block in module:
                if type(block).forward is not torch.nn.Module.forward:
                    fully_shard(block)
    fully_shard(policy)
    for method in ("compute_loss", "sample_actions"):
        register_fsdp_forward_method(policy, method)
    return loss_fn


def build_data(job: TrainJob, env: Dist, layout: BatchLayout, start_step: int):
    """Training loader from ``start_step`` and this rank's fixed validation micro-batches."""
    cfg = job.train
    table = D.EpisodeTable.load(job.dataset)
    train_eps, val_eps = D.split_episodes(table.episode_index, cfg.data.val_fraction, cfg.seed)
    frames = np.arange(len(table))
    train_frames = frames[np.isin(table.episode_index, train_eps)]
    val_frames = frames[np.isin(table.episode_index, val_eps)]
    cache = _frame_cache(job, env)
    normalizer = _normalizer(job)
    common = dict(
        root=job.dataset,
        spec=job.spec,
        model=job.model,
        normalizer=normalizer,
        table=table,
        frame_cache=cache,
        seed=cfg.seed,
    )
    train_set = D.ChunkDataset(**common, augment=cfg.data.augment, state_dropout=cfg.data.state_dropout)
    weights = D.task_weights(table.task_index[train_frames]) if cfg.data.task_sampling == "tasks" else None
    sampler = D.StepSampler(train_frames, layout, env.rank, cfg.seed, start_step, cfg.steps, weights)
    loader = D.make_loader(
        train_set, sampler, D.Collate(job.model, cfg.seed, cfg.noise_draws), cfg.data.loader_workers
    )
    val_set = D.ChunkDataset(**common, augment=None)
    val_collate = D.Collate(job.model, cfg.seed + 1, 1)
    picks = D.validation_picks(val_frames, cfg.data.val_samples)
    partners = D.camera_partners(picks, table)
    val_batches = []
    for items in D.validation_batches(picks, layout.micro, env.rank, env.world_size):
        batch = to_device(val_collate([val_set[i] for i in items]), env.device)
        lenders = val_collate([val_set[(partners[f], key)] for f, key in items])
        val_batches.append({**batch, "partner_obs": lenders["obs"].to(env.device)})
    return loader, val_batches


def _frame_cache(job: TrainJob, env: Dist):
    cfg = job.train.data
    cameras = [k for k in job.spec.features.image_features if k in job.model.image_keys]
    use = cfg.frame_cache
    if use is None:
        use = cache_bytes(job.dataset, cameras) <= cfg.cache_max_gib * 2**30
    if not use:
        return None
    cache_dir = Path(job.run_dir) / "frame_cache"
    if env.rank == 0:  # decode once; the other ranks wait, then memory-map the same files
        open_frame_cache(job.dataset, cache_dir, cameras)
    if dist.is_initialized():
        dist.barrier()
    return open_frame_cache(job.dataset, cache_dir, cameras)


def _normalizer(job: TrainJob) -> Normalizer:
    return Normalizer.from_stats(
        {k: {n: np.array(v, np.float32) for n, v in e.items()} for k, e in job.norm_stats.items()}
    )


def _sinks(job: TrainJob) -> list[MetricSink]:
    sinks: list[MetricSink] = [HistorySink(job.run_dir)]
    if job.mlflow_uri and job.mlflow_run_id:
        sinks.append(MlflowSink(job.mlflow_uri, job.mlflow_run_id))
    return sinks


def _use_bf16(cfg: TrainConfig, env: Dist) -> bool:
    return cfg.precision == "bfloat16" or (cfg.precision == "auto" and env.device.type == "cuda")


# ---------------------------------------------------------------------------------------------------------------
# Loop helpers
# ---------------------------------------------------------------------------------------------------------------


class _Meter:
    """Means of the step metrics over a log interval (averaged over ranks), and its throughput.

    Throughput counts only data loading + train_step time, not validation or checkpointing.
    """

    KEYS = (*LOSS_KEYS, "grad_norm", "lr")

    def __init__(self):
        self.sums, self.n, self.wait, self.busy = np.zeros(len(self.KEYS)), 0, 0.0, 0.0

    def add(self, metrics: dict[str, float], wait: float, busy: float) -> None:
        self.sums += [metrics[k] for k in self.KEYS]
        self.n, self.wait, self.busy = self.n + 1, self.wait + wait, self.busy + busy

    def reduce(self, env: Dist, global_batch: int) -> dict[str, float]:
        values = torch.tensor([*(self.sums / max(self.n, 1)), self.wait, self.busy], dtype=torch.float64)
        if dist.is_initialized() and env.world_size > 1:
            dist.all_reduce(values)
            values /= env.world_size
        row = dict(zip(self.KEYS, values[: len(self.KEYS)].tolist()))
        wait, busy = values[-2].item(), values[-1].item()
        row["step_time_s"] = busy / max(self.n, 1)
        row["samples_per_s"] = global_batch * self.n / max(busy, 1e-9)
        row["data_wait_frac"] = wait / max(busy, 1e-9)
        return row


def _progress(step: int, steps: int, row: dict[str, float]) -> str:
    aux = f", aux {row['aux']:.4f}" if row["aux"] else ""
    return (
        f"step {step}/{steps} loss {row['loss']:.4f} (action {row['action_flow']:.4f}, ear {row['ear_flow']:.4f}"
        f"{aux}) {row['samples_per_s']:.1f} samples/s, eta {(steps - step) * row['step_time_s']:.0f}s"
    )


def _emit(sinks: list[MetricSink], metrics: dict[str, float], step: int) -> None:
    for sink in sinks:
        sink.log_metrics(metrics, step)


def _validate(state: TrainState, job: TrainJob, batches: list[dict], env: Dist, autocast) -> dict[str, float]:
    model = state.policy
    model.eval()
    try:
        ctx = state.ema.swapped_in(model) if state.ema is not None else contextlib.nullcontext()
        with ctx:
            return validation_metrics(model, batches, job.spec, _normalizer(job), job.train, autocast)
    finally:
        model.train()


def _pruned(hook: PruningHook, step: int, metrics: dict[str, float], env: Dist) -> bool:
    """Rank 0 asks the hook; every rank gets its answer, so the worker group stops at the same step."""
    decision = torch.zeros(1, device=env.device)
    if env.rank == 0:
        decision[0] = float(hook(step, metrics))
    if dist.is_initialized() and env.world_size > 1:
        dist.broadcast(decision, src=0)
    return bool(decision.item())


def _maybe_fail(cfg: TrainConfig, env: Dist, step: int, run_dir: Path) -> None:
    """Fault injection: rank 0 raises once at ``fail_at_step`` (a marker file makes it once per run dir)."""
    marker = run_dir / f"fault_injected_at_{cfg.fail_at_step}"
    if cfg.fail_at_step is not None and step == cfg.fail_at_step and env.rank == 0 and not marker.exists():
        marker.touch()
        raise InjectedFault(f"train.fail_at_step={cfg.fail_at_step}: injected failure on rank 0")


def _save(state: TrainState, job: TrainJob, counters: dict[str, Any]) -> None:
    save_checkpoint(
        Path(job.run_dir) / "checkpoints",
        state.step,
        policy=state.policy,
        optimizer=state.optimizer,
        scheduler=state.scheduler,
        ema=state.ema,
        norm_stats=job.norm_stats,
        config=job.resolved_config(),
        counters=counters,
        keep_last=job.train.checkpoint.keep_last,
    )
