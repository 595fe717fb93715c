"""The policy contract: shapes per variant, noise draws, padding masks, determinism, input errors."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from torch import nn

from acot.model.policy import ACoTPolicy
from acot.model.siglip import KeypointTokens, spatial_soft_argmax, standardize_heat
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
    torch.manual_seed(0)
    cfg = tiny_config("ear")
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    kw = {"noise": torch.randn_like(actions), "coarse_noise": torch.randn_like(coarse), "time": torch.rand(2)}
    pad = torch.zeros(2, cfg.action_horizon, dtype=torch.bool)
    pad[0, -2:] = True
    coarse_pad = torch.zeros(2, cfg.ref_horizon, dtype=torch.bool)
    coarse_pad[1, -1] = True
    base = policy.compute_loss(obs, actions, coarse, action_is_pad=pad, coarse_is_pad=coarse_pad, **kw)
    changed_actions, changed_coarse = actions.clone(), coarse.clone()
    changed_actions[0, -1] += 5.0
    changed_coarse[1, -1] -= 5.0
    changed = policy.compute_loss(
        obs, changed_actions, changed_coarse, action_is_pad=pad, coarse_is_pad=coarse_pad, **kw
    )
    torch.testing.assert_close(changed["loss"], base["loss"])
    no_pad = policy.compute_loss(obs, actions, coarse, action_is_pad=torch.zeros_like(pad), **kw)
    torch.testing.assert_close(no_pad["loss"], policy.compute_loss(obs, actions, coarse, **kw)["loss"])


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


def test_conv_stem_keeps_the_token_grid_and_learns_from_pixels():
    """The conv stem is a drop-in for the patch stem: same tokens per camera, gradients reach its first layer."""
    torch.manual_seed(0)
    base = tiny_config("ear_iar")
    cfg = dataclasses.replace(base, vision=dataclasses.replace(base.vision, stem="conv"))
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    assert policy.vlm(obs).tokens.shape == ACoTPolicy(base).vlm(obs).tokens.shape
    actions, coarse = make_targets(cfg, batch=2)
    policy.compute_loss(obs, actions, coarse)["loss"].backward()
    first = policy.vlm.vision.patch_embedding.layers[0].weight
    assert first.shape == (32, 3, 3, 3) and first.grad.abs().sum() > 0


@pytest.mark.parametrize("channels", [16, 12])
def test_conv_stem_channels_double_per_layer_up_to_the_width(channels):
    """`stem_channels` sets the first layer (the costly one at full resolution); 12 channels is not a multiple
    of the 8 GroupNorm groups and must still build."""
    base = tiny_config("baseline")  # 32 px images, 8 px patches: three stride-2 layers, width 64
    vision = dataclasses.replace(base.vision, stem="conv", stem_channels=channels)
    policy = ACoTPolicy(dataclasses.replace(base, vision=vision))
    convs = [m for m in policy.vlm.vision.patch_embedding.layers if isinstance(m, torch.nn.Conv2d)]
    assert [c.out_channels for c in convs] == [channels, 2 * channels, min(64, 4 * channels), 64]
    obs = make_observation(policy.cfg, batch=2)
    assert policy.vlm(obs).tokens.shape[1] == ACoTPolicy(base).vlm(obs).tokens.shape[1]


def test_spatial_soft_argmax_matches_a_loop_reference():
    torch.manual_seed(0)
    heat = torch.randn(2, 3, 5, 7)
    got = spatial_soft_argmax(heat, 2.0)
    ys, xs = torch.linspace(-1, 1, 5), torch.linspace(-1, 1, 7)
    for b in range(2):
        for k in range(3):
            p = torch.softmax(2.0 * heat[b, k].flatten(), 0).view(5, 7)
            expected = torch.stack([(p.sum(1) * ys).sum(), (p.sum(0) * xs).sum()])
            torch.testing.assert_close(got[b, k], expected)
    peak = torch.full((1, 1, 5, 7), -1e4)
    peak[0, 0, 4, 1] = 0.0  # a single hot pixel: bottom row, second column
    torch.testing.assert_close(spatial_soft_argmax(peak)[0, 0], torch.tensor([1.0, -2 / 3]))


def test_standardize_heat_gives_each_map_zero_mean_unit_variance():
    torch.manual_seed(0)
    heat = torch.randn(2, 3, 5, 7) * torch.tensor([0.1, 1.0, 50.0])[None, :, None, None] + 3.0
    z = standardize_heat(heat)
    assert z.shape == heat.shape
    torch.testing.assert_close(z.flatten(2).mean(-1), torch.zeros(2, 3), atol=1e-5, rtol=0)
    torch.testing.assert_close(z.flatten(2).std(-1), torch.ones(2, 3), atol=1e-3, rtol=0)
    # the soft argmax of a standardized map does not depend on the map's scale or offset
    torch.testing.assert_close(
        spatial_soft_argmax(z),
        spatial_soft_argmax(standardize_heat(4.0 * heat - 1.0)),
        atol=1e-4,
        rtol=0,
    )
    assert torch.equal(standardize_heat(torch.full((1, 1, 4, 4), 2.5)), torch.zeros(1, 1, 4, 4))


def test_standardized_keypoints_start_peaked_where_raw_ones_start_flat():
    """The failure seen in three of four `sim` seeds: raw heatmaps of a freshly initialised net give a nearly
    uniform softmax over 32x32 positions, so every keypoint sits at the centre whatever the image. The
    standardized default starts with keypoints that move with the image."""
    torch.manual_seed(0)
    images = torch.rand(16, 3, 64, 64) * 2 - 1
    spread, entropy = {}, {}
    for heat, temperature in [("raw", 1.0), ("standardized", 2.0)]:
        vision = tiny_config("baseline").vision  # the conv net runs on any image size: 64 px, 32x32 maps
        cfg = dataclasses.replace(
            vision, keypoints=8, keypoint_channels=16, keypoint_heat=heat, keypoint_temperature=temperature
        )
        keypoints = KeypointTokens(cfg)
        assert keypoints.log_temperature.exp().item() == pytest.approx(temperature)
        with torch.no_grad():
            weights = (keypoints.heatmaps(images).flatten(2) * temperature).softmax(-1)  # [16, 8, 1024]
            entropy[heat] = -(weights * weights.log()).sum(-1).mean().item()
            spread[heat] = keypoints.coordinates(images).std(dim=0).norm(dim=-1).mean().item()
    flat = math.log(32 * 32)
    assert entropy["raw"] > flat - 0.2 and entropy["standardized"] < flat - 1.5, entropy
    assert spread["standardized"] > 10 * spread["raw"], spread


def test_keypoint_summary_is_one_token_per_camera_that_moves_with_the_keypoints():
    """`keypoint_readout=summary`: all K coordinates in one token per camera, trained through the same
    heatmaps; the token changes when (only) the keypoint coordinates do."""
    torch.manual_seed(0)
    base = tiny_config("ear_iar")
    vision = dataclasses.replace(base.vision, keypoints=4, keypoint_readout="summary")
    cfg = dataclasses.replace(base, vision=vision)
    assert cfg.image_tokens == base.image_tokens + 1
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    assert policy.vlm(obs).tokens.shape[1] == ACoTPolicy(base).vlm(obs).tokens.shape[1] + len(cfg.image_keys)
    actions, coarse = make_targets(cfg, batch=2)
    policy.compute_loss(obs, actions, coarse)["loss"].backward()
    summary = policy.vlm.vision.keypoints
    assert summary.features[0].weight.grad.abs().sum() > 0 and summary.log_temperature.grad != 0

    images = torch.rand(2, 3, cfg.image_size, cfg.image_size) * 2 - 1
    coords = summary.coordinates(images)  # [2, 4, 2]
    with torch.no_grad():
        token = summary(images)  # [2, 1, w]
        expected = summary.embedding(coords.flatten(1))[:, None, :]
    torch.testing.assert_close(token, expected)
    assert not torch.allclose(token[0], token[1])


def test_keypoint_tokens_follow_the_object_and_extend_each_cameras_tokens():
    """K extra tokens per camera; their coordinates move with a bright square, which patch tokens only
    encode through learned weights."""
    torch.manual_seed(0)
    base = tiny_config("ear_iar")
    cfg = dataclasses.replace(base, vision=dataclasses.replace(base.vision, keypoints=4))
    assert cfg.image_tokens == base.image_tokens + 4
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    tokens = policy.vlm(obs).tokens
    assert tokens.shape[1] == ACoTPolicy(base).vlm(obs).tokens.shape[1] + 4 * len(cfg.image_keys)
    actions, coarse = make_targets(cfg, batch=2)
    policy.compute_loss(obs, actions, coarse)["loss"].backward()
    keypoints = policy.vlm.vision.keypoints
    assert keypoints.features[0].weight.grad.abs().sum() > 0 and keypoints.log_temperature.grad != 0
    narrow = dataclasses.replace(cfg, vision=dataclasses.replace(cfg.vision, keypoint_channels=16))
    convs = [c for c in ACoTPolicy(narrow).vlm.vision.keypoints.features if isinstance(c, nn.Conv2d)]
    assert [c.out_channels for c in convs] == [16, 16, 4]

    with torch.no_grad():  # a feature map that is the image's brightness: keypoint = brightest spot
        for conv in (keypoints.features[0], keypoints.features[3], keypoints.features[6]):
            conv.weight.zero_(), conv.bias.zero_()
        # every channel: the sum of the 3 colours at the centre tap
        keypoints.features[0].weight[:, :, 1, 1] = 1.0
        keypoints.features[3].weight[:, :, 1, 1] = torch.eye(32)
        keypoints.features[6].weight[:, :, 0, 0] = 1.0 / 32
        keypoints.log_temperature.fill_(3.0)
        coords = []
        for row, col in [(2, 2), (24, 20)]:
            image = -torch.ones(1, 3, 32, 32)
            image[..., row : row + 6, col : col + 6] = 1.0
            coords.append(
                spatial_soft_argmax(keypoints.features(image), keypoints.log_temperature.exp())[0, 0]
            )
    (y0, x0), (y1, x1) = coords
    assert y0 < -0.5 and x0 < -0.5 and y1 > 0.4 and x1 > 0.1, coords
