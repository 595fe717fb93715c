"""Exponential moving average of the trainable weights, used for validation and for the exported policy.

``decay_t = min(decay, (1 + t) / (10 + t))``: the usual warmup of the decay (TF's ExponentialMovingAverage
with num_updates). With a constant 0.999 from step 0 a short run would export weights that are still ~37%
random initialisation after 1k steps; the warmup makes the average track the early, fast-changing weights and
reaches the official 0.999 after ~10k steps, where the official runs spend most of their 51k.

Works on plain tensors and on FSDP2 DTensor shards alike (each rank averages its own shards).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from torch import nn


class EMA:
    def __init__(self, model: nn.Module, decay: float):
        self.decay = decay
        self.shadow = {
            name: p.detach().clone().float() for name, p in model.named_parameters() if p.requires_grad
        }

    def decay_at(self, step: int) -> float:
        return min(self.decay, (1 + step) / (10 + step))

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        params = dict(model.named_parameters())
        current = [params[name].detach().float() for name in self.shadow]
        # One multi-tensor op (as torch.optim.swa_utils' EMA does) rather than a Python loop of lerps.
        torch._foreach_lerp_(list(self.shadow.values()), current, 1.0 - self.decay_at(step))

    @contextmanager
    @torch.no_grad()
    def swapped_in(self, model: nn.Module) -> Iterator[None]:
        """Run the block with the EMA weights in ``model``; the training weights come back afterwards."""
        params = dict(model.named_parameters())
        saved = {name: params[name].detach().clone() for name in self.shadow}
        for name, value in self.shadow.items():
            params[name].copy_(value)
        try:
            yield
        finally:
            for name, value in saved.items():
                params[name].copy_(value)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Full (unsharded) CPU tensors; a collective under FSDP2, so every rank must call it."""
        return {name: _full(t).cpu() for name, t in self.shadow.items()}

    @torch.no_grad()
    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        missing = sorted(set(self.shadow) - set(state))
        if missing:
            raise ValueError(f"EMA checkpoint lacks {len(missing)} weights, e.g. {missing[:3]}")
        for name, t in self.shadow.items():
            full = state[name].to(t.device if not hasattr(t, "device_mesh") else "cpu", torch.float32)
            if hasattr(t, "device_mesh"):  # a DTensor shard: keep only this rank's part
                from torch.distributed.tensor import distribute_tensor

                full = distribute_tensor(full.to(t.device_mesh.device_type), t.device_mesh, t.placements)
            t.copy_(full)


def _full(t: torch.Tensor) -> torch.Tensor:
    return t.full_tensor() if hasattr(t, "full_tensor") else t
