"""Multi-expert Gemma decoder: several weight sets ("experts") share each layer's attention.

Per layer every present stream (prefix tokens through the LLM weights, coarse-trajectory tokens through the
EAR expert, action tokens through the action expert) computes its own q/k/v with its own norms; the
streams are concatenated for ONE masked `scaled_dot_product_attention`, split back, and each stream applies
its own output projection, norms and GeGLU MLP. Experts conditioned on diffusion time use adaptive RMSNorm
(pi0.5 adaRMS: scale, shift and a residual gate regressed from the time embedding).

Module names follow the Gemma / LeRobot pi05 layout (`layers.{i}.self_attn.q_proj`, `mlp.gate_proj`,
`input_layernorm`, ...) so that pi0.5 weights map onto them by prefix substitution (weights.py).

Shape legend: b batch, n tokens of one stream, q all query tokens of a call, k all key tokens (cache +
queries), h query heads, g K/V heads (multi-query: g = 1), d head_dim, w stream width, L depth.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acot.model.config import GemmaConfig

_EPS = 1e-6


def _f32(x: Tensor) -> Tensor:
    # A Python-side check: the decoder runs hundreds of these per denoising step, where dispatch dominates.
    return x if x.dtype == torch.float32 else x.float()


def _as(x: Tensor, like: Tensor) -> Tensor:
    return x if x.dtype == like.dtype else x.to(like.dtype)


def _rms_normalize(x: Tensor) -> Tensor:
    # In float32 whatever the activation dtype: bf16 variance underflows for wide layers.
    return F.rms_norm(_f32(x), (x.shape[-1],), eps=_EPS)


class RMSNorm(nn.Module):
    """Gemma RMSNorm; the scale is (1 + weight), so a zero weight is the identity scale."""

    def __init__(self, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.zeros(dim))

    def forward(self, x: Tensor, cond: Tensor | None = None) -> tuple[Tensor, None]:
        return _as(_rms_normalize(x) * (1.0 + _f32(self.weight)), x), None


class AdaRMSNorm(nn.Module):
    """RMSNorm modulated by a condition: returns the normed input and a gate for the residual branch."""

    def __init__(self, dim: int, cond_dim: int):
        super().__init__()
        self.dense = nn.Linear(cond_dim, 3 * dim)  # [scale, shift, gate]; initialised with the policy

    def forward(self, x: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:  # x [b, n, w], cond [b, c]
        scale, shift, gate = self.dense(cond).unsqueeze(1).chunk(3, dim=-1)  # each [b, 1, w]
        normed = torch.addcmul(_f32(shift), _rms_normalize(x), 1.0 + _f32(scale))
        return _as(normed, x), _as(gate, x)


def _gated_residual(x: Tensor, y: Tensor, gate: Tensor | None) -> Tensor:
    return x + y if gate is None else torch.addcmul(x, y, gate)


# ---------------------------------------------------------------------------------------------------------
# Rotary position embedding (rotate-half convention, base 10k, as in Gemma)
# ---------------------------------------------------------------------------------------------------------


def rope_cos_sin(positions: Tensor, head_dim: int, base: float = 10_000.0) -> tuple[Tensor, Tensor]:
    """positions [b, q] -> cos, sin [b, 1, q, d] in float32."""
    exponent = torch.arange(0, head_dim, 2, device=positions.device, dtype=torch.float32) / head_dim
    inv_freq = base**-exponent  # [d/2]
    angles = positions.float()[..., None] * inv_freq  # [b, q, d/2]
    angles = torch.cat([angles, angles], dim=-1)[:, None]  # [b, 1, q, d]
    return angles.cos(), angles.sin()


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:  # x [b, h, q, d]
    x32 = _f32(x)
    x1, x2 = x32.chunk(2, dim=-1)
    return _as(torch.addcmul(x32 * cos, torch.cat([-x2, x1], dim=-1), sin), x)


def _cat(parts: list[Tensor], dim: int) -> Tensor:
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=dim)


# ---------------------------------------------------------------------------------------------------------
# One expert = one Gemma stack
# ---------------------------------------------------------------------------------------------------------


class GemmaAttention(nn.Module):
    """Only the projections: the attention itself is shared by all streams (MultiExpertGemma)."""

    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.num_heads, self.num_kv_heads, self.head_dim = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        self.q_proj = nn.Linear(cfg.width, cfg.num_heads * cfg.head_dim, bias=False)
        self.k_proj = nn.Linear(cfg.width, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.v_proj = nn.Linear(cfg.width, cfg.num_kv_heads * cfg.head_dim, bias=False)
        self.o_proj = nn.Linear(cfg.num_heads * cfg.head_dim, cfg.width, bias=False)

    def qkv(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """x [b, n, w] -> q [b, h, n, d], k and v [b, g, n, d]."""
        b, n, _ = x.shape
        q = self.q_proj(x).view(b, n, self.num_heads, self.head_dim).transpose(1, 2)
        k = self.k_proj(x).view(b, n, self.num_kv_heads, self.head_dim).transpose(1, 2)
        v = self.v_proj(x).view(b, n, self.num_kv_heads, self.head_dim).transpose(1, 2)
        return q, k, v


class GemmaMLP(nn.Module):
    """GeGLU: down(gelu_tanh(gate(x)) * up(x))."""

    def __init__(self, cfg: GemmaConfig):
        super().__init__()
        self.gate_proj = nn.Linear(cfg.width, cfg.mlp_dim, bias=False)
        self.up_proj = nn.Linear(cfg.width, cfg.mlp_dim, bias=False)
        self.down_proj = nn.Linear(cfg.mlp_dim, cfg.width, bias=False)

    def forward(self, x: Tensor) -> Tensor:
        return self.down_proj(F.gelu(self.gate_proj(x), approximate="tanh") * self.up_proj(x))


def _norm(width: int, cond_dim: int | None) -> nn.Module:
    return RMSNorm(width) if cond_dim is None else AdaRMSNorm(width, cond_dim)


class GemmaLayer(nn.Module):
    def __init__(self, cfg: GemmaConfig, cond_dim: int | None):
        super().__init__()
        self.input_layernorm = _norm(cfg.width, cond_dim)
        self.self_attn = GemmaAttention(cfg)
        self.post_attention_layernorm = _norm(cfg.width, cond_dim)
        self.mlp = GemmaMLP(cfg)


class GemmaStack(nn.Module):
    """Layers + final norm of one expert. `cond_dim` set: adaRMS conditioned on a [b, cond_dim] vector."""

    def __init__(self, cfg: GemmaConfig, cond_dim: int | None = None):
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList(GemmaLayer(cfg, cond_dim) for _ in range(cfg.depth))
        self.norm = _norm(cfg.width, cond_dim)


# ---------------------------------------------------------------------------------------------------------
# Shared-attention decoder
# ---------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class KVCache:
    """Per-layer prefix keys (after RoPE) and values, stacked over layers."""

    keys: Tensor  # [L, b, g, T, d]
    values: Tensor  # [L, b, g, T, d]

    def repeat_interleave(self, repeats: int) -> KVCache:
        """Each batch element `repeats` times in a row (several noise draws per observation)."""
        if repeats == 1:
            return self
        return KVCache(
            self.keys.repeat_interleave(repeats, dim=1), self.values.repeat_interleave(repeats, dim=1)
        )


def _attend(q: Tensor, k: Tensor, v: Tensor, mask: Tensor) -> Tensor:
    """q [b, h, q, d], k/v [b, g, k, d], mask [b, 1, q, k] (True = attend) -> [b, q, h*d]."""
    b, h, nq, d = q.shape
    g = k.shape[1]
    if g == 1:  # multi-query: a broadcast view, no copy
        k, v = k.expand(b, h, -1, d), v.expand(b, h, -1, d)
    elif g != h:
        k, v = k.repeat_interleave(h // g, dim=1), v.repeat_interleave(h // g, dim=1)
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
    return out.transpose(1, 2).reshape(b, nq, h * d)


class MultiExpertGemma(nn.Module):
    """Experts by stream name; all share depth, heads and head_dim (validated in ModelConfig)."""

    def __init__(self, experts: Mapping[str, tuple[GemmaConfig, int | None]]):
        super().__init__()
        self.experts = nn.ModuleDict({name: GemmaStack(cfg, cond) for name, (cfg, cond) in experts.items()})
        first = next(iter(experts.values()))[0]
        self.depth, self.head_dim = first.depth, first.head_dim

    def forward(
        self,
        streams: Mapping[str, Tensor],  # name -> [b, n, w_name], concatenated in this order
        conds: Mapping[str, Tensor | None],  # name -> adaRMS condition [b, w_name] or None
        attn_mask: Tensor,  # [b, q, k] bool, k = cache length + q
        positions: Tensor,  # [b, q] RoPE positions of the query tokens
        cache: KVCache | None = None,  # prefix K/V the queries also attend to
    ) -> dict[str, Tensor]:
        """Final-normed hidden states per stream."""
        hidden, _ = self._run(streams, conds, attn_mask, positions, cache, prefill=False)
        return {name: self.experts[name].norm(h, conds[name])[0] for name, h in hidden.items()}

    def prefill(self, stream: str, tokens: Tensor, attn_mask: Tensor, positions: Tensor) -> KVCache:
        """K/V of every layer for `tokens` [b, T, w]. The last layer's attention output, MLP and the
        final norm are skipped: no later computation reads the prefix's hidden states."""
        _, cache = self._run({stream: tokens}, {stream: None}, attn_mask, positions, None, prefill=True)
        assert cache is not None
        return cache

    def prefill_unused(self, stream: str) -> list[nn.Module]:
        """Modules of `stream` whose outputs `prefill` skips (they never influence any result)."""
        expert = self.experts[stream]
        last = expert.layers[-1]
        return [
            last.self_attn.q_proj,
            last.self_attn.o_proj,
            last.post_attention_layernorm,
            last.mlp,
            expert.norm,
        ]

    def _run(
        self,
        streams: Mapping[str, Tensor],
        conds: Mapping[str, Tensor | None],
        attn_mask: Tensor,
        positions: Tensor,
        cache: KVCache | None,
        prefill: bool,
    ) -> tuple[dict[str, Tensor], KVCache | None]:
        names = list(streams)
        lengths = [streams[name].shape[1] for name in names]
        hidden = dict(streams)
        cos, sin = rope_cos_sin(positions, self.head_dim)
        mask = attn_mask[:, None]  # [b, 1, q, k]
        new_keys: list[Tensor] = []
        new_values: list[Tensor] = []
        for i in range(self.depth):
            layers = {name: self.experts[name].layers[i] for name in names}
            gates, qs, ks, vs = {}, [], [], []
            for name in names:
                x, gates[name] = layers[name].input_layernorm(hidden[name], conds[name])
                q, k, v = layers[name].self_attn.qkv(x)
                qs.append(q)
                ks.append(k)
                vs.append(v)
            # one rotary pass over queries and keys together: [b, h + g, q, d]
            qk = apply_rope(torch.cat([_cat(qs, dim=2), _cat(ks, dim=2)], dim=1), cos, sin)
            q, k = qk.split([qs[0].shape[1], ks[0].shape[1]], dim=1)  # [b, h, q, d], [b, g, q, d]
            v = _cat(vs, dim=2)
            if prefill:
                new_keys.append(k)
                new_values.append(v)
                if i == self.depth - 1:
                    break
            if cache is not None:
                k = torch.cat([cache.keys[i], k], dim=2)
                v = torch.cat([cache.values[i], v], dim=2)
            attn = _attend(q, k, v, mask)  # [b, q, h*d]
            for name, out in zip(names, attn.split(lengths, dim=1) if len(names) > 1 else [attn]):
                layer = layers[name]
                x = _gated_residual(hidden[name], layer.self_attn.o_proj(out), gates[name])
                y, gate = layer.post_attention_layernorm(x, conds[name])
                hidden[name] = _gated_residual(x, layer.mlp(y), gate)
        if not prefill:
            return hidden, None
        return hidden, KVCache(torch.stack(new_keys), torch.stack(new_values))
