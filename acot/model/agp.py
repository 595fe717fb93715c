"""Action-Guided Prediction (AGP): noisy action tokens query the reasoners' guidance before the expert.

Guidance sources (keys of the `guides` dict): "explicit" = Z_ex, the coarse trajectory embedded by the EAR's
`in_proj` [b, H_ref, w_ear]; "implicit" = Z_im, the IAR tokens [b, L, w_act]. With both, each cross-attention
result s is concatenated with the action tokens and projected 2w -> w, the two branches are concatenated
and fused by self-attention (2w -> w). With one source the fusion is the official "MLP" over
concat(action, s): three Linear layers without activations, i.e. one linear map in a factored form.
The variant picks the module (`build_guidance`); the policy never branches on it.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acot.model.config import ModelConfig


class GuidanceAttention(nn.Module):
    """Multi-head attention of x [b, n, d_x] over context [b, m, d_c] -> [b, n, d_out].

    The input projections are followed by a second (attention) projection, mirroring the official module
    (Linear q/k/v around nn.MultiheadAttention). The pair is kept rather than collapsed so that parameter
    counts match the official model (~34M of glue at full size).
    """

    def __init__(self, query_dim: int, context_dim: int, out_dim: int, hidden_dim: int, num_heads: int):
        super().__init__()
        self.num_heads = num_heads
        self.q_proj = nn.Linear(query_dim, hidden_dim)
        self.k_proj = nn.Linear(context_dim, hidden_dim)
        self.v_proj = nn.Linear(context_dim, hidden_dim)
        self.attn_q = nn.Linear(hidden_dim, hidden_dim)
        self.attn_k = nn.Linear(hidden_dim, hidden_dim)
        self.attn_v = nn.Linear(hidden_dim, hidden_dim)
        self.attn_out = nn.Linear(hidden_dim, hidden_dim)
        self.fc_out = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: Tensor, context: Tensor) -> Tensor:
        def heads(t: Tensor) -> Tensor:  # [b, n, D] -> [b, h, n, D / h]
            return t.unflatten(-1, (self.num_heads, -1)).transpose(1, 2)

        q = heads(self.attn_q(self.q_proj(x)))
        k = heads(self.attn_k(self.k_proj(context)))
        v = heads(self.attn_v(self.v_proj(context)))
        out = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).flatten(2)  # [b, n, D]
        return self.fc_out(self.attn_out(out))


class NoGuidance(nn.Module):
    """Baseline (pi0.5 head): action tokens go to the expert unchanged."""

    def forward(self, tokens: Tensor, guides: dict[str, Tensor]) -> Tensor:
        return tokens


class SingleGuidance(nn.Module):
    """One reasoner: s = attn(tokens, guide); tokens' = MLP(concat(tokens, s))."""

    def __init__(self, source: str, width: int, context_dim: int, num_heads: int):
        super().__init__()
        self.source = source
        self.attn = GuidanceAttention(width, context_dim, width, width, num_heads)
        # As officially: three Linear layers without activations between them (one linear map, factored).
        self.fusion = nn.Sequential(
            nn.Linear(2 * width, width), nn.Linear(width, width), nn.Linear(width, width)
        )

    def forward(self, tokens: Tensor, guides: dict[str, Tensor]) -> Tensor:  # tokens [b, H, w]
        s = self.attn(tokens, guides[self.source])
        return self.fusion(torch.cat([tokens, s], dim=-1))


class DualGuidance(nn.Module):
    """EAR + IAR: two cross-attention branches, each projected 2w -> w, fused by self-attention."""

    def __init__(self, width: int, explicit_dim: int, num_heads: int):
        super().__init__()
        self.explicit_attn = GuidanceAttention(width, explicit_dim, width, width, num_heads)
        self.implicit_attn = GuidanceAttention(width, width, width, width, num_heads)
        self.explicit_proj = nn.Linear(2 * width, width)
        self.implicit_proj = nn.Linear(2 * width, width)
        self.fusion = GuidanceAttention(2 * width, 2 * width, width, width, num_heads)

    def forward(self, tokens: Tensor, guides: dict[str, Tensor]) -> Tensor:  # tokens [b, H, w]
        s_ex = self.explicit_attn(tokens, guides["explicit"])  # [b, H, w]
        s_im = self.implicit_attn(tokens, guides["implicit"])  # [b, H, w]
        fused = torch.cat(
            [
                self.explicit_proj(torch.cat([tokens, s_ex], dim=-1)),
                self.implicit_proj(torch.cat([tokens, s_im], dim=-1)),
            ],
            dim=-1,
        )  # [b, H, 2w]
        return self.fusion(fused, fused)


def build_guidance(cfg: ModelConfig) -> nn.Module:
    width, heads = cfg.action_expert.width, cfg.agp.num_heads
    builders = {
        "baseline": lambda: NoGuidance(),
        "ear": lambda: SingleGuidance("explicit", width, cfg.ear_expert.width, heads),
        "iar": lambda: SingleGuidance("implicit", width, width, heads),
        "ear_iar": lambda: DualGuidance(width, cfg.ear_expert.width, heads),
    }
    return builders[cfg.variant]()
