"""Learning signals: every variant overfits a tiny batch; gradients reach exactly the unfrozen parameters."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acot.model.config import ConditioningConfig, FreezeConfig
from acot.model.freeze import cast_frozen
from acot.model.policy import ACoTPolicy
from tests.model.helpers import VARIANTS, make_observation, make_targets, tiny_config


def _conditioning(kind: str) -> ConditioningConfig:
    if kind == "none":
        return ConditioningConfig()
    return ConditioningConfig(kind=kind, env_state_dim=3, keypoints=4, feed_noise=0.2)


def _extras(cfg, batch: int) -> dict[str, torch.Tensor] | None:
    """The batch extras a conditioning trains on (the environment state), None for the official model."""
    widths = cfg.conditioning.extras
    return {name: torch.randn(batch, width) for name, width in widths.items()} or None


def _fit(policy, obs, actions, coarse, steps: int, fixed_draws: bool) -> list[float]:
    opt = torch.optim.AdamW([p for p in policy.parameters() if p.requires_grad], lr=1e-3, weight_decay=0.0)
    noise, coarse_noise = torch.randn_like(actions), torch.randn_like(coarse)
    t = torch.linspace(0.8, 0.3, actions.shape[0])
    losses = []
    for _ in range(steps):
        if fixed_draws:
            out = policy.compute_loss(obs, actions, coarse, noise=noise, coarse_noise=coarse_noise, time=t)
        else:
            out = policy.compute_loss(obs, actions, coarse, noise_draws=4)
        opt.zero_grad()
        out["loss"].backward()
        opt.step()
        losses.append(out["loss"].item())
    return losses


@pytest.mark.parametrize("variant", VARIANTS)
def test_each_variant_overfits_a_tiny_batch(variant):
    """Fixed noise and flow times: the regression target is deterministic, so the loss must collapse."""
    torch.manual_seed(0)
    cfg = tiny_config(variant)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    losses = _fit(ACoTPolicy(cfg), obs, actions, coarse, steps=100, fixed_draws=True)
    assert losses[-1] < losses[0] / 10, (losses[0], losses[-1])


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["baseline", "ear_iar"])
def test_flow_matching_loss_drops_with_random_draws(variant):
    torch.manual_seed(0)
    cfg = tiny_config(variant)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    losses = _fit(ACoTPolicy(cfg), obs, actions, coarse, steps=300, fixed_draws=False)
    assert sum(losses[-20:]) / 20 < sum(losses[:5]) / 5 / 2


FREEZES = [
    FreezeConfig(),
    FreezeConfig(llm=True, embedder=True),
    FreezeConfig(llm=True, embedder=False, vision=True),
    FreezeConfig(ear_expert=True, action_expert=True),
]


@pytest.mark.parametrize(
    "freeze", FREEZES, ids=lambda f: "-".join(k for k, v in vars(f).items() if v is True) or "none"
)
@pytest.mark.parametrize(
    ("variant", "kind"), [("baseline", "none"), ("ear_iar", "none"), ("ear_iar", "object_state")]
)
def test_gradients_reach_exactly_the_unfrozen_parameters(variant, kind, freeze):
    torch.manual_seed(0)
    cfg = tiny_config(variant, state_mode="continuous", freeze=freeze, conditioning=_conditioning(kind))
    policy = ACoTPolicy(cfg)
    with torch.no_grad():  # open the adaRMS gates (zero at init) so every expert weight is on the path
        for name, p in policy.named_parameters():
            if ".dense." in name:
                p.normal_(std=0.05)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    policy.compute_loss(obs, actions, coarse, extras=_extras(cfg, 2))["loss"].backward()
    reached = {n for n, p in policy.named_parameters() if p.grad is not None and p.grad.abs().sum() > 0}
    trainable = {n for n, p in policy.named_parameters() if p.requires_grad}
    assert reached == trainable
    for flag, prefix in [
        ("llm", "decoder.experts.llm."),
        ("embedder", "vlm.embedder."),
        ("vision", "vlm.vision."),  # the keypoint net (vlm.vision.keypoints.*) freezes with the tower
    ]:
        if getattr(freeze, flag):
            assert not any(n.startswith(prefix) for n in trainable)
    # the LLM's last-layer output path is structurally unused, hence never trainable
    assert "decoder.experts.llm.layers.2.mlp.up_proj.weight" not in trainable
    assert "decoder.experts.llm.layers.2.self_attn.k_proj.weight" in trainable or freeze.llm
    if kind == "object_state":  # the conditioning's head and feeds are never frozen
        assert {n for n in reached if n.startswith("conditioning.")} == {
            n for n, _ in policy.named_parameters() if n.startswith("conditioning.")
        }


@pytest.mark.parametrize("extractor", ["downsample", "learnable_queries", "attention_pooling"])
@pytest.mark.parametrize("kind", ["none", "object_state"])
def test_gradients_come_in_the_parameters_own_layout(extractor, kind):
    """DDP copies each gradient into a bucket view laid out like its parameter; a gradient in other strides
    (even ones that only differ on a size-1 dim) costs a copy per step and a warning from every worker."""
    torch.manual_seed(0)
    cfg = tiny_config("ear_iar", state_mode="continuous", conditioning=_conditioning(kind))
    cfg = dataclasses.replace(cfg, iar=dataclasses.replace(cfg.iar, extractor=extractor, num_queries=1))
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    policy.compute_loss(obs, actions, coarse, noise_draws=2, extras=_extras(cfg, 2))["loss"].backward()
    mismatched = {
        n: (p.stride(), p.grad.stride())
        for n, p in policy.named_parameters()
        if p.grad is not None and p.grad.stride() != p.stride()
    }
    assert not mismatched
    if kind == "object_state":  # the conditioning's own parameters were checked too
        assert any(n.startswith("conditioning.") and p.grad is not None for n, p in policy.named_parameters())


def test_cast_frozen_stores_frozen_weights_in_bf16():
    cfg = tiny_config("ear", freeze=FreezeConfig(llm=True, embedder=True))
    policy = ACoTPolicy(cfg)
    cast = cast_frozen(policy)
    assert cast == sum(p.numel() for p in policy.parameters() if not p.requires_grad)
    assert policy.vlm.embedder.weight.dtype == torch.bfloat16
    assert policy.action_head.in_proj.weight.dtype == torch.float32
    cfg_cpu = dataclasses.replace(cfg)  # autocast runs the mixed-dtype model
    obs = make_observation(cfg_cpu, batch=2)
    actions, coarse = make_targets(cfg_cpu, batch=2)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        loss = policy.compute_loss(obs, actions, coarse)["loss"]
    assert torch.isfinite(loss)
