"""The policy contract: shapes per variant, noise draws, padding masks, determinism, input errors."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acot.model.policy import ACoTPolicy
from tests.model.helpers import VARIANTS, make_observation, make_targets, tiny_config


@pytest.mark.parametrize("variant", VARIANTS)
def test_shapes(variant):
    torch.manual_seed(0)
    cfg = tiny_config(variant)
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=3)
    actions, coarse = make_targets(cfg, batch=3)
    out = policy.compute_loss(obs, actions, coarse)
    assert out["loss"].shape == () and out["action_flow"].shape == ()
    assert out["action_flow_per_sample"].shape == (3,)
    if cfg.uses_ear:
        assert out["ear_flow"].shape == () and out["ear_flow_per_sample"].shape == (3,)
        torch.testing.assert_close(out["loss"], out["action_flow"] + out["ear_flow"])
    else:
        assert out["ear_flow"] is None and out["ear_flow_per_sample"] is None
        torch.testing.assert_close(out["loss"], out["action_flow"])
    sample = policy.sample_actions(obs, action_steps=2, ear_steps=2)
    assert sample["actions"].shape == (3, cfg.action_horizon, cfg.action_dim)
    assert ("coarse_actions" in sample) == cfg.uses_ear
    if cfg.uses_ear:
        assert sample["coarse_actions"].shape == (3, cfg.ref_horizon, cfg.action_dim)
    if cfg.uses_iar:
        prefix, cache = policy.encode_prefix(obs)
        assert cache.keys.shape == (cfg.llm.depth, 3, 1, prefix.tokens.shape[1], cfg.llm.head_dim)
        assert policy.iar(cache, prefix.mask).shape == (3, cfg.llm.depth, cfg.action_expert.width)


def test_noise_draws_reuse_the_prefix_and_average_per_observation():
    torch.manual_seed(0)
    cfg = tiny_config("ear_iar")
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    noise, coarse_noise, t = torch.randn(4, 6, 4), torch.randn(4, 4, 4), torch.tensor([0.2, 0.9, 0.5, 0.6])
    two = policy.compute_loss(
        obs, actions, coarse, noise_draws=2, noise=noise, coarse_noise=coarse_noise, time=t
    )
    singles = [
        policy.compute_loss(
            obs, actions, coarse, noise=noise[d::2], coarse_noise=coarse_noise[d::2], time=t[d::2]
        )
        for d in range(2)
    ]
    for key in ("loss", "action_flow", "ear_flow", "action_flow_per_sample", "ear_flow_per_sample"):
        torch.testing.assert_close(two[key], (singles[0][key] + singles[1][key]) / 2)


def test_padded_steps_are_excluded_from_the_loss():
    """A padded step's target changes while the noisy input x_t stays the same (the noise moves to
    compensate): the model's predictions are then unchanged, so the loss changes only if the step counts.
    (The noisy input itself is read at every step through attention, and the EAR's teacher-forced guide is
    the ground-truth coarse chunk: neither is masked, as officially.)"""
    torch.manual_seed(0)
    cfg = tiny_config("ear")
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    t = torch.tensor([0.3, 0.7])
    noise, coarse_noise = torch.randn_like(actions), torch.randn_like(coarse)
    pad = torch.zeros(2, cfg.action_horizon, dtype=torch.bool)
    pad[0, -2:] = True
    coarse_pad = torch.zeros(2, cfg.ref_horizon, dtype=torch.bool)
    coarse_pad[1, -1] = True

    def moved(x, x_noise, row, step, delta):  # x + delta and noise - delta (1 - t) / t at one step
        x, x_noise = x.clone(), x_noise.clone()
        x[row, step] += delta
        x_noise[row, step] -= delta * (1 - t[row]) / t[row]
        return x, x_noise

    def loss(a, c, a_noise, c_noise, masked=True):
        masks = {"action_is_pad": pad, "coarse_is_pad": coarse_pad} if masked else {}
        return policy.compute_loss(obs, a, c, noise=a_noise, coarse_noise=c_noise, time=t, **masks)

    base = loss(actions, coarse, noise, coarse_noise)
    new_actions, new_noise = moved(actions, noise, 0, -1, 5.0)
    changed = loss(new_actions, coarse, new_noise, coarse_noise)
    for key in ("loss", "action_flow", "ear_flow", "action_flow_per_sample"):
        torch.testing.assert_close(changed[key], base[key])
    new_coarse, new_coarse_noise = moved(coarse, coarse_noise, 1, -1, -5.0)
    changed = loss(actions, new_coarse, noise, new_coarse_noise)
    torch.testing.assert_close(changed["ear_flow"], base["ear_flow"])
    torch.testing.assert_close(changed["ear_flow_per_sample"], base["ear_flow_per_sample"])
    # unmasked, the same changes do change the losses
    plain = loss(actions, coarse, noise, coarse_noise, masked=False)
    assert (
        loss(new_actions, coarse, new_noise, coarse_noise, masked=False)["action_flow"]
        > plain["action_flow"] + 1
    )
    assert (
        loss(actions, new_coarse, noise, new_coarse_noise, masked=False)["ear_flow"] > plain["ear_flow"] + 1
    )
    no_pad = policy.compute_loss(
        obs,
        actions,
        coarse,
        action_is_pad=torch.zeros_like(pad),
        noise=noise,
        coarse_noise=coarse_noise,
        time=t,
    )
    torch.testing.assert_close(no_pad["loss"], plain["loss"])


def test_determinism_under_a_seed():
    cfg = tiny_config("ear_iar")
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)

    def run(seed):
        torch.manual_seed(seed)
        policy = ACoTPolicy(cfg)
        loss = policy.compute_loss(obs, actions, coarse)["loss"]
        return loss, policy.sample_actions(obs, 2, 2)["actions"]

    (l1, a1), (l2, a2), (l3, a3) = run(0), run(0), run(1)
    assert torch.equal(l1, l2) and torch.equal(a1, a2)
    assert not torch.equal(a1, a3) and not torch.equal(l1, l3)


@pytest.mark.parametrize("state_mode", ["discrete", "continuous"])
def test_state_modes(state_mode):
    torch.manual_seed(0)
    cfg = tiny_config("ear_iar", state_mode=state_mode, max_token_len=64)
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    assert torch.isfinite(policy.compute_loss(obs, actions, coarse)["loss"])
    prefix = policy.vlm(obs)
    expected = 2 * cfg.image_tokens + cfg.max_token_len + (state_mode == "continuous")
    assert prefix.tokens.shape[1] == expected
    # the state changes what the policy sees in both modes
    moved = make_observation(cfg, batch=2, state=-obs.state)
    assert not torch.allclose(policy.vlm(moved).tokens, prefix.tokens)


def test_masked_state_token_is_invisible():
    """Train-time state dropout: a masked state token must not reach the actions by any path."""
    torch.manual_seed(0)
    cfg = tiny_config("ear_iar", state_mode="continuous")
    policy = ACoTPolicy(cfg).eval()
    obs = make_observation(cfg, batch=2)
    mask = torch.tensor([False, True])
    hidden = dataclasses.replace(obs, state_mask=mask)
    moved = dataclasses.replace(make_observation(cfg, batch=2, state=-obs.state), state_mask=mask)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    coarse = torch.randn(2, cfg.ref_horizon, cfg.action_dim)
    a = policy.sample_actions(hidden, action_steps=2, ear_steps=2, noise=noise, coarse_noise=coarse)[
        "actions"
    ]
    b = policy.sample_actions(moved, action_steps=2, ear_steps=2, noise=noise, coarse_noise=coarse)["actions"]
    torch.testing.assert_close(a[0], b[0])  # masked: the state's value does not matter
    assert not torch.allclose(a[1], b[1])  # visible: it does


def test_bad_targets_are_rejected():
    cfg = tiny_config("ear")
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    with pytest.raises(ValueError, match=r"actions must be \[b, H, a\]"):
        policy.compute_loss(obs, actions[:, :-1], coarse)
    with pytest.raises(ValueError, match="needs coarse_actions"):
        policy.compute_loss(obs, actions, None)
    with pytest.raises(ValueError, match="noise_draws"):
        policy.compute_loss(obs, actions, coarse, noise_draws=0)
