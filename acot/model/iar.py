"""Implicit Action Reasoner (IAR): one action-prior token per LLM layer, read from the prefix K/V cache.

For layer l a query (learned, or the mean of the layer's keys) attends over that layer's prefix tokens in a
projected space; the pooled result is projected to the action-expert width, giving Z_im [b, L, w_act].
Consecutive layers share projectors in groups of `projector_group_size` (official: 3 -> 6 sets for 18
layers). The three official extractors differ only in where the query comes from and in the attention
width, so they are one module built from a query component and a width:

- `downsample` (official default): one learned query per layer, width head_dim / kv_downsample_ratio.
- `learnable_queries`: `num_queries` learned queries per layer (mean over them), width heads * head_dim.
- `attention_pooling`: the query is the (masked) mean of the layer's keys, width heads * head_dim.

Unlike the official code, padded prefix tokens (absent cameras, prompt padding) are masked out here, unless
`iar.mask_padding=false` restores the official pooling over every prefix token.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acot.model.config import ModelConfig
from acot.model.gemma import KVCache


class GroupedLinear(nn.Module):
    """A Linear per group of `group_size` consecutive layers: x [..., L, n, i] -> [..., L, n, o]."""

    def __init__(self, num_groups: int, group_size: int, in_dim: int, out_dim: int):
        super().__init__()
        self.group_size = group_size
        self.weight = nn.Parameter(torch.empty(num_groups, in_dim, out_dim))
        self.bias = nn.Parameter(torch.empty(num_groups, out_dim))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.weight, std=0.02)
        nn.init.zeros_(self.bias)

    def forward(self, x: Tensor) -> Tensor:
        weight = self.weight.repeat_interleave(self.group_size, dim=0)  # [L, i, o]
        bias = self.bias.repeat_interleave(self.group_size, dim=0)  # [L, o]
        return torch.einsum("...lni,lio->...lno", x, weight) + bias[:, None, :]


class LearnedQueries(nn.Module):
    def __init__(self, depth: int, num_queries: int, dim: int, init_std: float = 0.02):
        super().__init__()
        self.init_std = init_std
        self.queries = nn.Parameter(torch.empty(depth, num_queries, dim))
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.queries, std=self.init_std)

    def forward(self, keys: Tensor, mask: Tensor | None) -> Tensor:  # -> [L, q, d], shared by the batch
        # Through a view: its backward hands the parameter a gradient in the parameter's own strides. Used
        # bare, the batch-broadcast einsum returns one strided (64, 1, 1) for a [L, 1, d] parameter, which
        # DDP's gradient bucket (64, 64, 1) flags as "Grad strides do not match bucket view strides".
        # Without autograd (inference) the parameter itself: a view made under no_grad of a parameter has
        # requires_grad but no grad_fn, which module hooks (FlopCounterMode's tracker) cannot handle.
        return self.queries.view(self.queries.shape) if torch.is_grad_enabled() else self.queries


class MeanKeyQuery(nn.Module):
    def forward(self, keys: Tensor, mask: Tensor | None) -> Tensor:  # keys [b, L, T, d], mask [b, T] -> [b, L, 1, d]
        if mask is None:  # every token, padding included (official)
            return keys.mean(dim=2, keepdim=True)
        weights = mask.to(keys.dtype)[:, None, :, None]
        return (keys * weights).sum(dim=2, keepdim=True) / weights.sum(dim=2, keepdim=True).clamp(min=1.0)


class LayerwiseExtractor(nn.Module):
    def __init__(
        self,
        query: nn.Module,
        depth: int,
        group_size: int,
        kv_dim: int,
        attn_dim: int,
        num_heads: int,
        out_dim: int,
    ):
        super().__init__()
        groups = depth // group_size
        assert groups * group_size == depth and attn_dim % num_heads == 0, "validated in ModelConfig"
        self.query, self.num_heads = query, num_heads
        self.q_proj = GroupedLinear(groups, group_size, kv_dim, attn_dim)
        self.k_proj = GroupedLinear(groups, group_size, kv_dim, attn_dim)
        self.v_proj = GroupedLinear(groups, group_size, kv_dim, attn_dim)
        self.out_proj = GroupedLinear(groups, group_size, attn_dim, out_dim)

    def forward(self, keys: Tensor, values: Tensor, mask: Tensor | None) -> Tensor:
        """keys, values [b, L, T, d], mask [b, T] (None: attend to every token) -> Z_im [b, L, out_dim]."""

        def heads(x: Tensor) -> Tensor:  # [b, L, n, D] -> [b, L, h, n, D / h]
            return x.unflatten(-1, (self.num_heads, -1)).transpose(2, 3)

        q = self.q_proj(self.query(keys, mask))  # [b or none, L, q, D]
        q = heads(q.expand(keys.shape[0], *q.shape[-3:]))  # batch broadcast after projecting, not before
        k, v = heads(self.k_proj(keys)), heads(self.v_proj(values))
        attn_mask = None if mask is None else mask[:, None, None, None, :]
        pooled = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
        pooled = pooled.mean(dim=3).flatten(2)  # mean over queries -> [b, L, D]
        return self.out_proj(pooled[:, :, None, :])[:, :, 0, :]


def _learned_queries(cfg: ModelConfig) -> LearnedQueries:
    return LearnedQueries(cfg.llm.depth, cfg.iar.queries, cfg.llm.head_dim, cfg.iar.query_init_std)


def _downsample(cfg: ModelConfig) -> tuple[nn.Module, int]:
    return _learned_queries(cfg), cfg.llm.head_dim // cfg.iar.kv_downsample_ratio


def _learnable_queries(cfg: ModelConfig) -> tuple[nn.Module, int]:
    return _learned_queries(cfg), cfg.iar.num_heads * cfg.llm.head_dim


def _attention_pooling(cfg: ModelConfig) -> tuple[nn.Module, int]:
    return MeanKeyQuery(), cfg.iar.num_heads * cfg.llm.head_dim


EXTRACTORS: dict[str, Callable[[ModelConfig], tuple[nn.Module, int]]] = {
    "downsample": _downsample,
    "learnable_queries": _learnable_queries,
    "attention_pooling": _attention_pooling,
}


class ImplicitActionReasoner(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        query, attn_dim = EXTRACTORS[cfg.iar.extractor](cfg)
        self.extractor = LayerwiseExtractor(
            query,
            depth=cfg.llm.depth,
            group_size=cfg.iar.projector_group_size,
            kv_dim=cfg.llm.head_dim,
            attn_dim=attn_dim,
            num_heads=cfg.iar.num_heads,
            out_dim=cfg.action_expert.width,
        )
        self.mask_padding = cfg.iar.mask_padding

    def forward(self, cache: KVCache, prefix_mask: Tensor) -> Tensor:
        """Prefix cache [L, b, g, T, d] and mask [b, T] -> Z_im [b, L, w_act]."""
        # K/V heads are averaged (the official model has one, g = 1); layers move next to the batch.
        keys = cache.keys.mean(dim=2).transpose(0, 1)  # [b, L, T, d]
        values = cache.values.mean(dim=2).transpose(0, 1)
        return self.extractor(keys, values, prefix_mask if self.mask_padding else None)
