"""Parameter report of a model config, built on the `meta` device (no memory, seconds even at 3.8B)."""

from __future__ import annotations

from typing import Any

import torch

from acot.model.config import ModelConfig
from acot.model.policy import ACoTPolicy


def model_info(cfg: ModelConfig) -> dict[str, Any]:
    """-> {variant, total_params, trainable_params, components: {name: {params, trainable}}, tokens}."""
    with torch.device("meta"):
        policy = ACoTPolicy(cfg)
    components = {}
    for name, modules in policy.components().items():
        params = [p for module in modules for p in module.parameters()]
        components[name] = {
            "params": sum(p.numel() for p in params),
            "trainable": sum(p.numel() for p in params if p.requires_grad),
        }
    total = sum(p.numel() for p in policy.parameters())
    assert total == sum(c["params"] for c in components.values()), "components() must cover every parameter"
    prefix_tokens = (
        len(cfg.image_keys) * cfg.image_tokens + cfg.max_token_len + (cfg.state_mode == "continuous")
    )
    return {
        "variant": cfg.variant,
        "total_params": total,
        "trainable_params": sum(p.numel() for p in policy.parameters() if p.requires_grad),
        "components": components,
        "tokens": {
            "prefix": prefix_tokens,
            "ear": cfg.ref_horizon if cfg.uses_ear else 0,
            "action": cfg.action_horizon,
        },
    }
