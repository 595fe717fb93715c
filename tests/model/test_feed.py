"""Suffix feeds (acot/model/feed.py): the keypoint coordinates into the action and EAR streams."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from safetensors.torch import save_file

from acot.model.config import AuxConfig, VisionConfig
from acot.model.policy import ACoTPolicy
from acot.model.weights import init_from_pi05
from tests.model.helpers import make_observation, make_targets, tiny_config
from tests.model.test_weights import lerobot_pi05_state

K = 4


def feed_config(variant: str = "ear_iar", feed: bool = True):
    base = tiny_config(variant)
    return dataclasses.replace(base, vision=dataclasses.replace(base.vision, keypoints=K, keypoint_feed=feed))


def test_the_prefix_carries_each_cameras_keypoints_and_zeros_for_an_absent_one():
    torch.manual_seed(0)
    cfg = feed_config()
    policy = ACoTPolicy(cfg).eval()
    obs = make_observation(cfg, batch=3)  # sample 0 has no second camera
    keypoints = policy.vlm(obs).keypoints
    c = len(cfg.image_keys)
    assert keypoints.shape == (3, c * K * 2)
    net = policy.vlm.vision.keypoints
    for i, key in enumerate(cfg.image_keys):
        expected = net.coordinates(obs.images[key]).flatten(1)  # [b, K * 2], what the tokens embed too
        expected = expected * obs.image_masks[key][:, None]
        torch.testing.assert_close(keypoints.view(3, c, K * 2)[:, i], expected)
    assert (
        not keypoints.view(3, c, K * 2)[0, -1].any() and keypoints.view(3, c, K * 2)[1:, -1].abs().sum() > 0
    )
    assert policy.keypoint_feed in policy.components()["glue"]


def test_the_keypoint_feed_conditions_both_streams_and_sampling():
    torch.manual_seed(0)
    policy = ACoTPolicy(feed_config()).eval()
    cfg = policy.cfg
    obs = make_observation(cfg, batch=3)
    keypoints = policy.vlm(obs).keypoints
    feed = policy.keypoint_feed
    for name, head in (("action", policy.action_head), ("ear", policy.ear.head)):
        x, t = torch.randn(3, 4, cfg.action_dim), torch.rand(3)
        tokens, cond = head.embed(x, t)
        got_tokens, got_cond = policy.fed(name, (tokens, cond), {"keypoints": keypoints})
        lin_t, lin_c = feed.to_tokens[name], feed.to_cond[name]
        torch.testing.assert_close(got_tokens, tokens + (keypoints @ lin_t.weight.T + lin_t.bias)[:, None])
        torch.testing.assert_close(got_cond, cond + keypoints @ lin_c.weight.T + lin_c.bias)
    noise = torch.randn(3, cfg.action_horizon, cfg.action_dim)
    coarse_noise = torch.randn(3, cfg.ref_horizon, cfg.action_dim)
    before = policy.sample_actions(obs, 2, 2, noise=noise, coarse_noise=coarse_noise)
    with torch.no_grad():
        for name in ("action", "ear"):
            feed.to_cond[name].weight.mul_(50.0)  # only the keypoints' share of the condition changes
    after = policy.sample_actions(obs, 2, 2, noise=noise, coarse_noise=coarse_noise)
    for key in ("coarse_actions", "actions"):
        assert not torch.allclose(before[key], after[key]), key


@pytest.mark.parametrize("variant", ["baseline", "ear_iar"])
def test_the_flow_losses_train_the_keypoint_net_through_the_feed(variant):
    """With the keypoint tokens' coordinate embedding zeroed, the coordinates reach the loss only through the
    feed: the heatmap net gets gradients with the feed and none without it (not detached, unlike the
    estimate's feed)."""
    obs = make_observation(feed_config(variant), batch=2)
    grads = {}
    for feed in (True, False):
        torch.manual_seed(0)
        cfg = feed_config(variant, feed)
        policy = ACoTPolicy(cfg)
        net = policy.vlm.vision.keypoints
        with torch.no_grad():
            net.coord_embedding.weight.zero_()
        out = policy.compute_loss(obs, *make_targets(cfg, batch=2), noise_draws=2)
        out["action_flow"].backward()
        grads[feed] = net.features[0].weight.grad
    assert grads[True].abs().sum() > 0
    assert grads[False] is None or not grads[False].any()


def test_without_the_feed_the_model_and_its_initial_weights_are_unchanged():
    """The feed is registered after every other module, so turning it on leaves the rest of the
    initialisation (the seeds' results) as it was."""
    torch.manual_seed(0)
    plain = ACoTPolicy(feed_config(feed=False))
    torch.manual_seed(0)
    fed = ACoTPolicy(feed_config(feed=True))
    assert plain.keypoint_feed is None
    fed_params = dict(fed.named_parameters())
    for name, p in plain.named_parameters():
        assert torch.equal(p, fed_params[name]), name
    assert {n for n in fed_params if n not in dict(plain.named_parameters())} == {
        f"keypoint_feed.{lin}.{stream}.{p}"
        for lin in ("to_tokens", "to_cond")
        for stream in ("action", "ear")
        for p in ("weight", "bias")
    }


def test_pi05_initialisation_keeps_both_feeds_as_new_glue(tmp_path):
    base = tiny_config("ear_iar")
    save_file(lerobot_pi05_state(base), str(tmp_path / "model.safetensors"))
    cfg = dataclasses.replace(
        feed_config(), aux=AuxConfig(kind="env_state_guide", dim=3, feed_source="truth", feed_noise=0.4)
    )
    report = init_from_pi05(ACoTPolicy(cfg), tmp_path)  # strict: raises on anything missing
    assert {n.split(".")[0] for n in report.new} >= {"feed", "keypoint_feed"}
    assert not report.missing and not report.mismatched


def test_keypoint_feed_errors_name_the_fix():
    with pytest.raises(ValueError, match="needs keypoints: set vision.keypoints"):
        VisionConfig(keypoint_feed=True)
    with pytest.raises(ValueError, match="keypoint_feed must be true or false"):
        VisionConfig(keypoints=4, keypoint_feed="yes")
