"""Named model sizes. `full` is the official shape; `small` trains on CPU in minutes; `tiny` is for tests."""

from __future__ import annotations

import difflib
from collections.abc import Callable

from acot.model.config import (
    BYTE_VOCAB_SIZE,
    WORD_VOCAB_SIZE,
    FlowConfig,
    FreezeConfig,
    GemmaConfig,
    IARConfig,
    ModelConfig,
    TokenizerConfig,
    VisionConfig,
)


def full() -> ModelConfig:
    """PaliGemma 3B (SigLIP So400m/14 at 224 + Gemma 2B) with two Gemma-300M experts, LLM frozen."""
    return ModelConfig(freeze=FreezeConfig(llm=True, embedder=True))


def small() -> ModelConfig:
    """~4M parameters, two 64x64 cameras, trained from scratch by the embedded pipeline on 2 CPU cores.

    Sized by what the 15-minute CPU budget buys, because on `sim` closed-loop success follows the number of
    samples seen more than the model's size: Lift-only, this shape trains on samples much faster than the
    earlier 8M shape (LLM width 256, experts 192, 48 byte tokens) and came close to that shape's success
    after the same number of steps in much less wall time (docs/experiments/sim-log.md, docs/performance.md).
    Depth 3 keeps one IAR projector group of 3 layers as in the official model; 16 px patches (16 tokens per
    camera) and word tokens (12 for the longest `sim` instruction, 43 as bytes) keep the prefix short. The
    28M shape before that (width 384, depth 6, 8 px patches) ran several times slower per sample than the 8M
    one and never succeeded within the budget (same docs).
    """
    llm = GemmaConfig(width=128, depth=3, mlp_dim=384, num_heads=4, num_kv_heads=1, head_dim=32)
    expert = GemmaConfig(width=128, depth=3, mlp_dim=384, num_heads=4, num_kv_heads=1, head_dim=32)
    return ModelConfig(
        action_dim=7,
        state_dim=9,
        image_size=64,
        max_token_len=16,
        tokenizer=TokenizerConfig(kind="words", vocab_size=WORD_VOCAB_SIZE),
        vision=VisionConfig(patch_size=16, width=128, depth=2, mlp_dim=384, num_heads=2),
        llm=llm,
        ear_expert=expert,
        action_expert=expert,
        iar=IARConfig(num_heads=4),
    )


def tiny() -> ModelConfig:
    """A few million parameters for unit tests: depth 3 (one IAR projector group), 32x32 images."""
    llm = GemmaConfig(width=128, depth=3, mlp_dim=384, num_heads=4, num_kv_heads=1, head_dim=32)
    expert = GemmaConfig(width=96, depth=3, mlp_dim=256, num_heads=4, num_kv_heads=1, head_dim=32)
    return ModelConfig(
        action_dim=4,
        action_horizon=6,
        ref_horizon=4,
        state_dim=5,
        image_size=32,
        max_token_len=16,
        tokenizer=TokenizerConfig(kind="bytes", vocab_size=BYTE_VOCAB_SIZE),
        vision=VisionConfig(patch_size=8, width=64, depth=2, mlp_dim=128, num_heads=2),
        llm=llm,
        ear_expert=expert,
        action_expert=expert,
        iar=IARConfig(num_heads=4),
    )


def parity() -> ModelConfig:
    """The official model at the parity harness's small shape (benchmarks/parity_official.py): openpi's
    `dummy` Gemma at depth 6 for the LLM and both experts, SigLIP S/16 at 64 px, a 1024-token vocabulary, the
    official camera names and the switches that restore the official computation (docs/model.md)."""
    gemma = GemmaConfig(width=64, depth=6, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16)
    return ModelConfig(
        action_dim=8,
        state_dim=8,
        state_mode="discrete",
        image_keys=("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"),
        image_size=64,
        max_token_len=12,
        tokenizer=TokenizerConfig(kind="sentencepiece", vocab_size=1024),
        vision=VisionConfig(patch_size=16, width=384, depth=12, mlp_dim=1536, num_heads=6),
        llm=gemma,
        ear_expert=gemma,
        action_expert=gemma,
        iar=IARConfig(num_heads=8, mask_padding=False),
        flow=FlowConfig(mask_padded_steps=False, time_precision="float32"),
    )


PRESETS: dict[str, Callable[[], ModelConfig]] = {"tiny": tiny, "small": small, "full": full, "parity": parity}


def get_preset(name: str) -> ModelConfig:
    if name not in PRESETS:
        close = difflib.get_close_matches(str(name), list(PRESETS), n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown model preset {name!r}; choose one of {tuple(PRESETS)}.{hint}")
    return PRESETS[name]()
