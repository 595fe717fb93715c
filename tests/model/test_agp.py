"""Action-Guided Prediction: which guidance module each variant builds, and the official fusion's form."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from acot.model.agp import DualGuidance, NoGuidance, SingleGuidance, build_guidance
from tests.model.helpers import tiny_config


@pytest.mark.parametrize(
    ("variant", "module", "source"),
    [
        ("baseline", NoGuidance, None),
        ("ear", SingleGuidance, "explicit"),
        ("iar", SingleGuidance, "implicit"),
        ("ear_iar", DualGuidance, None),
    ],
)
def test_each_variant_builds_its_guidance(variant, module, source):
    guidance = build_guidance(tiny_config(variant))
    assert type(guidance) is module
    if source is not None:
        assert guidance.source == source


@pytest.mark.parametrize("variant", ["ear", "iar"])
def test_single_guidance_fusion_is_the_official_linear_map(variant):
    """As in the official model: three Linear layers (2w -> w -> w -> w) with no activation between them,
    so the fusion is one affine map: fusion(a + b) + fusion(0) == fusion(a) + fusion(b)."""
    torch.manual_seed(0)
    cfg = tiny_config(variant)
    width = cfg.action_expert.width
    fusion = build_guidance(cfg).fusion
    layers = list(fusion.children())
    assert len(layers) == 3 and all(type(layer) is nn.Linear for layer in layers)
    assert [(layer.in_features, layer.out_features) for layer in layers] == [
        (2 * width, width),
        (width, width),
        (width, width),
    ]
    with torch.no_grad():
        for layer in layers:  # well away from zero, so a nonlinearity between them would show
            layer.weight.normal_(std=1.0 / layer.in_features**0.5)
            layer.bias.normal_()
        a, b = torch.randn(2, 5, 2 * width), torch.randn(2, 5, 2 * width)
        lhs = fusion(a + b) + fusion(torch.zeros_like(a))
        rhs = fusion(a) + fusion(b)
    torch.testing.assert_close(lhs, rhs, atol=1e-5, rtol=0)
