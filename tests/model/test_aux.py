"""The auxiliary environment-state target: a reference readout, its place in the loss, what it trains, errors."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acot.model.config import AuxConfig
from acot.model.policy import ACoTPolicy
from tests.model.helpers import make_observation, make_targets, tiny_config

DIM = 5


def aux_config(variant: str = "ear_iar", weight: float = 0.5):
    return tiny_config(variant, aux=AuxConfig(kind="env_state", dim=DIM, weight=weight))


def reference_readout(policy: ACoTPolicy, obs) -> torch.Tensor:
    """The head written out per sample: softmax attention of the learned queries over the valid prefix
    tokens of the last layer's (head-averaged) keys and values, then the MLP."""
    prefix, cache = policy.encode_prefix(obs)
    head = policy.aux
    rows = []
    for i in range(obs.batch_size):
        valid = prefix.mask[i]
        k = cache.keys[-1, i].mean(0)[valid]  # [T_valid, d]
        v = cache.values[-1, i].mean(0)[valid]
        weights = torch.softmax(head.queries @ k.T / k.shape[-1] ** 0.5, dim=-1)  # [q, T_valid]
        rows.append(head.readout((weights @ v).flatten()))
    return torch.stack(rows)


def test_loss_adds_the_weighted_error_of_a_reference_readout():
    torch.manual_seed(0)
    cfg = aux_config(weight=0.5)
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=3)
    actions, coarse = make_targets(cfg, batch=3)
    env_state = torch.randn(3, DIM)
    out = policy.compute_loss(obs, actions, coarse, env_state=env_state)
    want = (reference_readout(policy, obs) - env_state).pow(2).mean(-1)
    torch.testing.assert_close(out["aux_per_sample"], want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["aux"], want.mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss"], out["action_flow"] + out["ear_flow"] + 0.5 * out["aux"])


def test_without_the_head_the_loss_has_no_aux_part():
    cfg = tiny_config("ear_iar")
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    out = policy.compute_loss(obs, *make_targets(cfg, batch=2))
    assert policy.aux is None and out["aux"] is None and out["aux_per_sample"] is None


def test_the_target_trains_the_vision_tower_and_llm_but_not_inference():
    torch.manual_seed(0)
    cfg = aux_config("baseline")
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    out = policy.compute_loss(obs, *make_targets(cfg, batch=2), env_state=torch.randn(2, DIM))
    out["aux"].backward()
    # The point of the target: its gradient reaches the parts that read the cameras.
    for part in ("vision", "llm"):
        grads = [p.grad for m in policy.components()[part] for p in m.parameters() if p.grad is not None]
        assert grads and any(g.abs().sum() > 0 for g in grads), part
    assert all(p.grad is None for p in policy.components()["action_expert"][0].parameters())
    # Inference never runs the head: a policy without it, same other weights, samples the same actions.
    plain = ACoTPolicy(dataclasses.replace(cfg, aux=AuxConfig()))
    missing, unexpected = plain.load_state_dict(policy.state_dict(), strict=False)
    assert not missing and unexpected and all(k.startswith("aux.") for k in unexpected)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    torch.testing.assert_close(
        policy.sample_actions(obs, 2, 2, noise=noise)["actions"],
        plain.sample_actions(obs, 2, 2, noise=noise)["actions"],
    )


def test_a_target_the_images_determine_is_learnt():
    """Each sample's front camera is dimmed by its own factor: the head must read that factor back out."""
    torch.manual_seed(0)
    cfg = aux_config("baseline", weight=1.0)
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=6, mask_camera=False)
    factor = torch.linspace(0.2, 1.0, 6)
    key = cfg.image_keys[0]
    obs = dataclasses.replace(obs, images={**obs.images, key: obs.images[key] * factor[:, None, None, None]})
    target = ((factor - factor.mean()) / factor.std())[:, None].expand(6, DIM).contiguous()
    actions, _ = make_targets(cfg, batch=6)
    optimizer = torch.optim.Adam(policy.parameters(), lr=3e-3)
    losses = []
    for _ in range(60):
        optimizer.zero_grad()
        out = policy.compute_loss(obs, actions, env_state=target)
        out["aux"].backward()
        optimizer.step()
        losses.append(out["aux"].item())
    assert losses[-1] < 0.1 * losses[0], losses[::10]


def test_errors_name_the_fix():
    with pytest.raises(ValueError, match="aux.dim"):
        AuxConfig(kind="env_state")
    with pytest.raises(ValueError, match="aux.kind"):
        AuxConfig(kind="object_pose")
    with pytest.raises(ValueError, match="aux.kind=none"):
        AuxConfig(kind="env_state", dim=3, weight=0.0)
    cfg = aux_config()
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    with pytest.raises(ValueError, match="observation.environment_state"):
        policy.compute_loss(obs, actions, coarse)
    with pytest.raises(ValueError, match=r"\[2, 5\]"):
        policy.compute_loss(obs, actions, coarse, env_state=torch.zeros(2, 3))
