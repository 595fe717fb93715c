"""One optimizer step, as a function of (state, micro-batches): no I/O, no logging, no global RNG.

``TrainState`` holds what a step changes. Every random draw of the step (flow noise and time) arrives inside
the micro-batches (seeded per sample by ``data.py``), so ``train_step`` is deterministic given its inputs: the
property behind exact resume and the global-batch invariance of the loss.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import torch
from torch import nn

from acot.model.observation import Observation
from acot.model.policy import ACoTPolicy
from acot.train.ema import EMA

TARGETS = ("actions", "coarse_actions", "action_is_pad", "coarse_is_pad", "noise", "coarse_noise", "time")
LOSS_KEYS = ("loss", "action_flow", "ear_flow", "aux")  # None (skipped) where the model lacks the part


class FlowLoss(nn.Module):
    """``compute_loss`` as a module ``forward``: DDP only synchronises gradients of work done in forward."""

    def __init__(self, policy: ACoTPolicy, noise_draws: int):
        super().__init__()
        self.policy, self.noise_draws = policy, noise_draws

    def forward(self, obs: Observation, **targets: torch.Tensor) -> dict[str, torch.Tensor | None]:
        return batch_loss(self.policy, {**targets, "obs": obs}, self.noise_draws)


def batch_loss(policy: ACoTPolicy, batch: dict, noise_draws: int) -> dict[str, torch.Tensor | None]:
    """compute_loss on a collated batch (acot/train/data.Collate, to_device's keys) with its own flow draws."""
    return policy.compute_loss(
        batch["obs"],
        batch["actions"],
        batch["coarse_actions"],
        noise_draws,
        batch["action_is_pad"],
        batch["coarse_is_pad"],
        noise=batch["noise"],
        coarse_noise=batch["coarse_noise"],
        time=batch["time"],
        extras=batch.get("extras"),
    )


@dataclass
class TrainState:
    policy: ACoTPolicy  # the bare module (EMA, checkpoints and export read its parameter names)
    loss_fn: nn.Module  # FlowLoss, possibly wrapped in DDP
    optimizer: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LRScheduler
    ema: EMA | None
    step: int = 0  # optimizer steps taken


def to_device(batch: dict, device: torch.device) -> dict:
    """The model's inputs of a collated batch (acot/train/data.Collate) on ``device``."""
    out = {k: v.to(device, non_blocking=True) for k, v in batch.items() if k in TARGETS}
    out["extras"] = {k: v.to(device, non_blocking=True) for k, v in batch.get("extras", {}).items()}
    out["obs"] = batch["obs"].to(device)
    return out


def train_step(
    state: TrainState,
    micro_batches: list[dict],  # already on the device, `accumulation` equal-sized micro-batches
    *,
    clip_grad_norm: float,
    autocast_dtype: torch.dtype | None,  # torch.bfloat16 on GPU, None for fp32
) -> dict[str, float]:
    """Accumulate gradients over the micro-batches, clip, step AdamW + schedule + EMA. -> this rank's metrics."""
    state.optimizer.zero_grad(set_to_none=True)
    n = len(micro_batches)
    totals = dict.fromkeys(LOSS_KEYS, 0.0)
    device_type = micro_batches[0]["actions"].device.type
    for i, batch in enumerate(micro_batches):
        # Only the last micro-batch all-reduces gradients (DDP); the others accumulate locally.
        last = i == n - 1
        sync = (
            contextlib.nullcontext()
            if last or not hasattr(state.loss_fn, "no_sync")
            else state.loss_fn.no_sync()
        )
        autocast = torch.autocast(device_type, dtype=autocast_dtype, enabled=autocast_dtype is not None)
        with sync, autocast:
            out = state.loss_fn(batch["obs"], **{k: v for k, v in batch.items() if k != "obs"})
            (out["loss"] / n).backward()
        for key in totals:
            if out.get(key) is not None:
                totals[key] += out[key].item() / n
    params = [p for p in state.policy.parameters() if p.requires_grad]
    grad_norm = torch.nn.utils.clip_grad_norm_(params, clip_grad_norm)
    lr = state.optimizer.param_groups[0]["lr"]
    state.optimizer.step()
    state.scheduler.step()
    if state.ema is not None:
        state.ema.update(state.policy, state.step)
    state.step += 1
    grad_norm = grad_norm.full_tensor() if hasattr(grad_norm, "full_tensor") else grad_norm
    return {**totals, "grad_norm": float(grad_norm), "lr": lr}
