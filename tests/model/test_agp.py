"""Action-Guided Prediction: which guidance module each variant builds, and what `agp.skip` changes."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acot.model.agp import DualGuidance, NoGuidance, SingleGuidance, Skip, build_guidance
from acot.model.config import AGPConfig
from tests.model.helpers import tiny_config


@pytest.mark.parametrize(
    ("variant", "module"),
    [("baseline", NoGuidance), ("ear", SingleGuidance), ("iar", SingleGuidance), ("ear_iar", DualGuidance)],
)
def test_each_variant_builds_its_guidance_and_skip_wraps_it(variant, module):
    cfg = tiny_config(variant)
    assert type(build_guidance(cfg)) is module
    wrapped = build_guidance(dataclasses.replace(cfg, agp=AGPConfig(num_heads=cfg.agp.num_heads, skip=True)))
    assert type(wrapped) is (module if variant == "baseline" else Skip)  # the baseline has nothing to skip
    if variant != "baseline":
        assert type(wrapped.inner) is module


def _spread(tokens: torch.Tensor) -> float:
    """How different the H action tokens of a sample are from each other, relative to their size."""
    return float((tokens - tokens.mean(dim=1, keepdim=True)).norm() / tokens.norm())


def test_skip_keeps_each_noisy_action_token_distinct_at_initialisation():
    # What the skip option (off by default) is for: the official fusion ends in self-attention over the
    # action tokens, uniform at init, so every token leaves it (almost) equal and thousands of times smaller;
    # the expert is first handed no information about which noisy action is which.
    torch.manual_seed(0)
    cfg = tiny_config("ear_iar")
    width, ear_width = cfg.action_expert.width, cfg.ear_expert.width
    tokens = torch.randn(4, cfg.action_horizon, width)
    guides = {"explicit": torch.randn(4, cfg.ref_horizon, ear_width), "implicit": torch.randn(4, 3, width)}
    official = DualGuidance(width, ear_width, cfg.agp.num_heads)
    for module in official.modules():  # the policy's initialisation: N(0, 0.02), zero biases
        if isinstance(module, torch.nn.Linear):
            torch.nn.init.normal_(module.weight, std=0.02)
            torch.nn.init.zeros_(module.bias)
    with torch.no_grad():
        plain = official(tokens, guides)
        skipped = Skip(official)(tokens, guides)
    assert _spread(tokens) > 0.9
    assert _spread(plain) < 0.05 and plain.norm() < 0.05 * tokens.norm()
    assert _spread(skipped) > 0.9
    torch.testing.assert_close(skipped - tokens, plain)
