"""The object-state conditioning's keypoints (acot/model/keypoints.py): the prefix's per-camera coordinates,
the summary token, their training through the feed, the spatial soft-argmax and standardised heatmaps, and
where the conditioning's parameters live."""

from __future__ import annotations

import math

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

import acot.model.conditioning as conditioning_module
from acot.model.info import model_info
from acot.model.keypoints import KeypointSummary, spatial_soft_argmax, standardize_heat
from acot.model.policy import ACoTPolicy
from acot.model.weights import NEW_PREFIXES, init_from_pi05
from tests.model.helpers import make_observation, make_targets, tiny_config
from tests.model.test_conditioning import (
    DIM,
    PREFIXES,
    K,
    object_state_config,
    object_state_policy,
)
from tests.model.test_weights import lerobot_pi05_state

# ---------------------------------------------------------------------------------------------------------
# The keypoints: prefix token, suffix feed, the net itself
# ---------------------------------------------------------------------------------------------------------


def test_the_prefix_carries_each_cameras_keypoints_and_zeros_for_an_absent_one():
    policy = object_state_policy().eval()
    cfg = policy.cfg
    obs = make_observation(cfg, batch=3)  # sample 0 has no second camera
    prefix = policy.vlm(obs)
    keypoints = prefix.keypoints
    c = len(cfg.image_keys)
    assert keypoints.shape == (3, c * K * 2)
    net = policy.vlm.vision.keypoints
    assert isinstance(net, KeypointSummary)
    for i, key in enumerate(cfg.image_keys):
        expected = net.coordinates(obs.images[key]).flatten(1)  # [b, K * 2], what the token embeds too
        expected = expected * obs.image_masks[key][:, None]
        torch.testing.assert_close(keypoints.view(3, c, K * 2)[:, i], expected)
    per_camera = keypoints.view(3, c, K * 2)
    assert (
        not per_camera[0, -1].any()
        and per_camera[1:, -1].abs().sum() > 0
        and per_camera[:, 0].abs().sum() > 0
    )
    # one summary token per camera
    base = tiny_config("ear_iar")
    assert cfg.image_tokens == base.image_tokens + 1
    assert prefix.tokens.shape[1] == ACoTPolicy(base).vlm(obs).tokens.shape[1] + c


@pytest.mark.parametrize("variant", ["baseline", "ear_iar"])
def test_the_flow_losses_train_the_keypoint_net_through_the_feed(variant):
    """With the summary token's embedding of the coordinates zeroed, the coordinates reach the flow loss only
    through the keypoint feed: the heatmap net gets gradients with the feed and none with the feed zeroed
    (not detached, unlike the estimate's feed)."""
    grads = {}
    for open_feed in (True, False):
        policy = object_state_policy(variant)
        cfg = policy.cfg
        obs = make_observation(cfg, batch=2)
        net = policy.vlm.vision.keypoints
        with torch.no_grad():
            net.embedding[0].weight.zero_()
            if not open_feed:
                for p in policy.conditioning.keypoint_feed.parameters():
                    p.zero_()
        out = policy.compute_loss(
            obs, *make_targets(cfg, batch=2), noise_draws=2, extras={"env_state": torch.randn(2, DIM)}
        )
        out["action_flow"].backward()
        grads[open_feed] = net.features[0].weight.grad
    assert grads[True] is not None and grads[True].abs().sum() > 0
    assert grads[False] is None or not grads[False].any()


def test_the_keypoint_feed_leaves_the_rest_of_the_initialisation_unchanged(monkeypatch):
    """The keypoint feed is built without drawing from the global RNG and initialised after every other
    module, so the rest of the policy's initial weights (the published seeds') are what they were without it."""

    real = conditioning_module.SuffixFeed

    def without_keypoint_feed(cfg, dim):  # the keypoint feed (its input is c * K * 2 wide) as an empty module
        return real(cfg, dim) if dim == DIM else nn.Module()

    cfg = object_state_config()
    torch.manual_seed(0)
    fed = ACoTPolicy(cfg)
    monkeypatch.setattr(conditioning_module, "SuffixFeed", without_keypoint_feed)
    torch.manual_seed(0)
    plain = ACoTPolicy(cfg)
    fed_params = dict(fed.named_parameters())
    for name, p in plain.named_parameters():
        assert torch.equal(p, fed_params[name]), name
    assert {n for n in fed_params if n not in dict(plain.named_parameters())} == {
        f"conditioning.keypoint_feed.{lin}.{stream}.{p}"
        for lin in ("to_tokens", "to_cond")
        for stream in ("action", "ear")
        for p in ("weight", "bias")
    }
    # initialised like the rest of the glue: N(0, 0.02), zero biases
    feed = fed.conditioning.keypoint_feed.to_tokens["action"]
    assert not feed.bias.any() and 0.01 < feed.weight.std().item() < 0.03


def test_conditioning_parameters_live_under_their_own_prefixes():
    for variant in ("baseline", "ear_iar"):
        official = dict(ACoTPolicy(tiny_config(variant)).named_parameters())
        extended = dict(object_state_policy(variant).named_parameters())
        added = {n for n in extended if n.startswith(PREFIXES)}
        assert added and {n.split(".")[0] for n in added} >= {"conditioning", "vlm"}
        assert any(n.startswith("vlm.vision.keypoints.") for n in added)
        assert not any(n.startswith(PREFIXES) for n in official)
        # the extension adds only those, and the official model's parameters keep their names and shapes
        assert set(extended) - added == set(official)
        for name, p in official.items():
            assert extended[name].shape == p.shape, name
    tops = {n.split(".")[0] for n in official}
    assert tops == {"vlm", "decoder", "action_head", "ear", "iar", "guidance"}
    assert {n.split(".")[1] for n in official if n.startswith("vlm.")} == {"vision", "projector", "embedder"}


def test_components_count_the_keypoint_net_with_the_vision_tower():
    policy = object_state_policy()
    parts = policy.components()
    assert parts["conditioning"] == [policy.conditioning]
    ids = [id(p) for modules in parts.values() for m in modules for p in m.parameters()]
    assert len(ids) == len(set(ids))  # disjoint ...
    assert set(ids) == {id(p) for p in policy.parameters()}  # ... and complete
    vision = {id(p) for m in parts["vision"] for p in m.parameters()}
    assert {id(p) for p in policy.vlm.vision.keypoints.parameters()} <= vision
    cfg = policy.cfg
    info = model_info(cfg)
    count = sum(p.numel() for n, p in policy.named_parameters() if n.startswith("conditioning."))
    assert info["components"]["conditioning"]["params"] == count
    plain = model_info(tiny_config("ear_iar"))
    keypoint_net = sum(p.numel() for p in policy.vlm.vision.keypoints.parameters())
    assert info["components"]["vision"]["params"] == plain["components"]["vision"]["params"] + keypoint_net
    assert info["tokens"]["prefix"] == plain["tokens"]["prefix"] + len(cfg.image_keys)


def test_pi05_initialisation_keeps_the_conditioning_as_new_glue(tmp_path):
    base = tiny_config("ear_iar")
    save_file(lerobot_pi05_state(base), str(tmp_path / "model.safetensors"))
    policy = object_state_policy("ear_iar", feed_noise=0.4)
    report = init_from_pi05(policy, tmp_path)  # strict: raises on anything missing
    assert not report.missing and not report.mismatched and not report.unexpected
    names = [n for n, _ in policy.named_parameters()]
    assert set(report.new) == {n for n in names if n.startswith(NEW_PREFIXES)}
    assert {n for n in names if n.startswith(PREFIXES)} <= set(report.new)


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


def test_standardized_keypoints_start_peaked_where_the_raw_maps_are_flat():
    """The failure seen in three of four `sim` seeds with raw heatmaps: a freshly initialised net's maps give a
    nearly uniform softmax over 32x32 positions, so every keypoint sits at the centre whatever the image. The
    standardized maps the net's softmax sees start with keypoints that move with the image."""
    torch.manual_seed(0)
    images = torch.rand(16, 3, 64, 64) * 2 - 1  # the conv net runs on any image size: 64 px, 32x32 maps
    net = KeypointSummary(width=64, keypoints=8, channels=16, temperature=2.0)
    assert net.log_temperature.exp().item() == pytest.approx(2.0)
    flat = math.log(32 * 32)
    with torch.no_grad():
        for module in net.modules():  # the policy's initialisation of its convolutions
            if isinstance(module, nn.Conv2d):
                nn.init.normal_(module.weight, std=0.02)
                nn.init.zeros_(module.bias)
        raw = net.features(images)
        weights = (net.heatmaps(images).flatten(2) * 2.0).softmax(-1)  # [16, 8, 1024]
        raw_weights = raw.flatten(2).softmax(-1)
        entropy = -(weights * weights.log()).sum(-1).mean().item()
        raw_entropy = -(raw_weights * raw_weights.log()).sum(-1).mean().item()
        spread = net.coordinates(images).std(dim=0).norm(dim=-1).mean().item()
        raw_spread = spatial_soft_argmax(raw).std(dim=0).norm(dim=-1).mean().item()
    assert raw_entropy > flat - 0.2 and entropy < flat - 1.5, (raw_entropy, entropy)
    assert spread > 10 * raw_spread, (spread, raw_spread)
    assert net.flatness(images).mean().item() == pytest.approx(entropy / flat, rel=1e-4)


def test_the_summary_token_moves_with_the_keypoints_and_trains_them():
    policy = object_state_policy("ear_iar")
    cfg = policy.cfg
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    with torch.no_grad():  # close the keypoint feed: the coordinates reach the loss through the token only
        for p in policy.conditioning.keypoint_feed.parameters():
            p.zero_()
    policy.compute_loss(obs, actions, coarse, extras={"env_state": torch.randn(2, DIM)})["loss"].backward()
    summary = policy.vlm.vision.keypoints
    assert summary.features[0].weight.grad.abs().sum() > 0 and summary.log_temperature.grad != 0
    assert summary.embedding[0].weight.grad.abs().sum() > 0  # the token itself reaches the loss
    images = torch.rand(2, 3, cfg.image_size, cfg.image_size) * 2 - 1
    with torch.no_grad():
        coords = summary.coordinates(images)  # [2, K, 2]
        token = summary.embed(coords)
        assert coords.shape == (2, K, 2) and token.shape == (2, 1, cfg.vision.width)
        assert not torch.allclose(token[0], token[1])
        moved = summary.embed(coords.flip(0))
    torch.testing.assert_close(moved, token.flip(0))  # a function of the coordinates only
    # the tower appends it to each image's patch tokens
    features, got = policy.vlm.vision.encode(images)
    assert features.shape[1] == (cfg.image_size // cfg.vision.patch_size) ** 2 + 1
    torch.testing.assert_close(got, coords)


def test_keypoints_follow_a_bright_square():
    """Their coordinates move with a bright square, which patch tokens only encode through learned weights."""
    policy = object_state_policy("baseline")
    keypoints = policy.vlm.vision.keypoints
    channels = policy.cfg.conditioning.keypoint_channels
    convs = [c for c in keypoints.features if isinstance(c, nn.Conv2d)]
    assert [c.out_channels for c in convs] == [channels, channels, K]
    with torch.no_grad():  # a feature map that is the image's brightness: keypoint = brightest spot
        for conv in convs:
            conv.weight.zero_(), conv.bias.zero_()
        convs[0].weight[:, :, 1, 1] = 1.0  # every channel: the sum of the 3 colours at the centre tap
        convs[1].weight[:, :, 1, 1] = torch.eye(channels)
        convs[2].weight[:, :, 0, 0] = 1.0 / channels
        keypoints.log_temperature.fill_(3.0)
        coords = []
        for row, col in [(2, 2), (24, 20)]:
            image = -torch.ones(1, 3, 32, 32)
            image[..., row : row + 6, col : col + 6] = 1.0
            coords.append(keypoints.coordinates(image)[0, 0])
    (y0, x0), (y1, x1) = coords
    assert y0 < -0.5 and x0 < -0.5 and y1 > 0.4 and x1 > 0.1, coords
