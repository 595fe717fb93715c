"""Auxiliary training targets read from the prefix cache: a training-only shortcut to what the cameras show.

The action loss teaches a tower trained from scratch where objects are only through the noisy flow targets of
whole action chunks, and slowly: on `sim` a policy given the cube's pose in its state lifts it after 800 steps,
one that must read it from 64 px images needs ~2400 (README). Where the demos carry privileged simulator
state (``observation.environment_state``: object poses, relative to the gripper among them), regressing it
from the prefix supervises localisation directly, through the same K/V the action expert attends to.

    none        no auxiliary target (the official model; every real-robot or LIBERO dataset)
    env_state   E [b, e]: learned queries attend over the last LLM layer's prefix K/V, an MLP reads E out;
                loss = weight * mean squared error of the normalised E

Only `compute_loss` calls the head: inference, export and serving never need environment state.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acot.model.config import ModelConfig
from acot.model.gemma import KVCache


class EnvStateHead(nn.Module):
    """Prefix cache -> predicted normalised environment state [b, e]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        aux, d = cfg.aux, cfg.llm.head_dim
        self.queries = nn.Parameter(torch.empty(aux.num_queries, d))  # [q, d]
        self.readout = nn.Sequential(
            nn.Linear(aux.num_queries * d, aux.hidden), nn.GELU(), nn.Linear(aux.hidden, aux.dim)
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.queries, std=0.02)

    def forward(self, cache: KVCache, prefix_mask: Tensor) -> Tensor:  # -> [b, e]
        # The last layer's K/V have passed through every prefix layer, so fitting them shapes all of them.
        keys = cache.keys[-1].mean(dim=1)  # [b, T, d] (K/V heads averaged, as in the IAR)
        values = cache.values[-1].mean(dim=1)
        q = self.queries.expand(keys.shape[0], *self.queries.shape)  # [b, q, d]
        pooled = F.scaled_dot_product_attention(q, keys, values, attn_mask=prefix_mask[:, None, :])
        return self.readout(pooled.flatten(1))


AUX_HEADS: dict[str, Callable[[ModelConfig], nn.Module]] = {"env_state": EnvStateHead}


def build_aux(cfg: ModelConfig) -> nn.Module | None:
    return None if cfg.aux.kind == "none" else AUX_HEADS[cfg.aux.kind](cfg)


def aux_loss(prediction: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """(mean squared error over the batch, per sample [b]) of [b, e] predictions against [b, e] targets."""
    per_sample = (prediction.float() - target.float()).pow(2).mean(dim=-1)
    return per_sample.mean(), per_sample
