"""Attention-mask and position rules over the token sequence [prefix | stream_1 | stream_2 | ...].

- The prefix (images, text, optional state token) attends bidirectionally to its valid tokens, never to
  any stream.
- Each stream (EAR coarse tokens, action tokens) attends to the valid prefix and to all of its own tokens;
  streams never see each other (EAR and action tokens are independent given the prefix).
- Positions: prefix tokens are numbered over valid tokens; every stream starts right after the last valid
  prefix token, as if it were the only suffix.

`joint_attention_mask` is the whole-sequence mask (used by uncached reference passes); the cached passes
use its two row blocks, `prefix_attention_mask` and `suffix_attention_mask`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor


def prefix_attention_mask(prefix_mask: Tensor) -> Tensor:
    """[b, T] bool -> [b, T, T] (True = query row may attend key column).

    Padded prefix queries also read the valid prefix: their outputs are never used (padded keys are masked
    for every query), and a row with at least one key keeps the softmax finite.
    """
    t = prefix_mask.shape[1]
    return prefix_mask[:, None, :].expand(-1, t, -1)


# The official attention's fill for masked logits (big_vision's gemma); finite, so a row with no valid key
# becomes a uniform average over all keys rather than NaN
_BIG_NEG = -2.3819763e38


def padded_prefix_attention_mask(prefix_mask: Tensor, dtype: torch.dtype = torch.float32) -> Tensor:
    """The official prefix mask, as an additive float mask [b, T, T]: valid queries attend to the valid
    prefix; padded queries have no valid key, so they average the values of every key uniformly.

    Used only where the padded tokens' K/V are read (the official IAR, `iar.mask_padding=false`): otherwise
    `prefix_attention_mask`, whose valid rows are the same.
    """
    valid = prefix_mask[:, :, None] & prefix_mask[:, None, :]  # [b, T, T]
    return torch.zeros(valid.shape, dtype=dtype, device=prefix_mask.device).masked_fill(~valid, _BIG_NEG)


def suffix_attention_mask(prefix_mask: Tensor, stream_lengths: Sequence[int]) -> Tensor:
    """Stream queries over [prefix cache | streams]: [b, T] -> [b, S, T + S], S = sum(stream_lengths)."""
    b = prefix_mask.shape[0]
    segment = torch.cat(
        [
            torch.full((n,), s, dtype=torch.long, device=prefix_mask.device)
            for s, n in enumerate(stream_lengths)
        ]
    )
    own_stream = segment[:, None] == segment[None, :]  # [S, S] block diagonal
    s = segment.numel()
    return torch.cat([prefix_mask[:, None, :].expand(-1, s, -1), own_stream[None].expand(b, -1, -1)], dim=2)


def joint_attention_mask(prefix_mask: Tensor, stream_lengths: Sequence[int]) -> Tensor:
    """The full [b, N, N] mask of [prefix | streams], N = T + S: the prefix rows see no stream."""
    b, t = prefix_mask.shape
    s = sum(stream_lengths)
    prefix_rows = torch.cat(
        [
            prefix_attention_mask(prefix_mask),
            torch.zeros(b, t, s, dtype=torch.bool, device=prefix_mask.device),
        ],
        dim=2,
    )
    return torch.cat([prefix_rows, suffix_attention_mask(prefix_mask, stream_lengths)], dim=1)


def prefix_positions(prefix_mask: Tensor, clamp: bool = True) -> Tensor:
    """[b, T] -> [b, T] long: index among valid tokens (padding repeats its neighbour's index). Padding before
    the first valid token is at -1 officially, at 0 with `clamp` (only padded tokens' K/V see the difference)."""
    positions = prefix_mask.long().cumsum(dim=1) - 1
    return positions.clamp(min=0) if clamp else positions


def suffix_positions(prefix_mask: Tensor, stream_lengths: Sequence[int]) -> Tensor:
    """[b, T] -> [b, S]: every stream counts from the number of valid prefix tokens."""
    start = prefix_mask.long().sum(dim=1, keepdim=True)  # [b, 1]
    offsets = torch.cat([torch.arange(n, device=prefix_mask.device) for n in stream_lengths])
    return start + offsets[None]
