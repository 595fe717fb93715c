"""The conditioning extension (acot/model/conditioning.py, acot/model/keypoints.py): `none` is the official
model; `object_state` adds spatial-softmax keypoints (a summary token per camera in the prefix, their
coordinates fed to the suffix) and an environment-state head whose loss is added with `weight` and whose
value the suffix reads (the true E + feed noise in training, the detached estimate otherwise)."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from safetensors.torch import save_file
from torch import nn

import acot.model.conditioning as conditioning_module
from acot.model.conditioning import NoConditioning
from acot.model.config import ConditioningConfig
from acot.model.gemma import KVCache
from acot.model.info import model_info
from acot.model.keypoints import KeypointSummary, spatial_soft_argmax, standardize_heat
from acot.model.policy import ACoTPolicy
from acot.model.weights import NEW_PREFIXES, init_from_pi05
from tests.model.helpers import VARIANTS, make_observation, make_targets, tiny_config
from tests.model.test_weights import lerobot_pi05_state

DIM = 5  # width of the environment state E
K = 4  # keypoints per camera
PREFIXES = ("conditioning.", "vlm.vision.keypoints.")  # where the conditioning's parameters live


def object_state_config(variant: str = "ear_iar", weight: float = 0.5, feed_noise: float = 0.0):
    conditioning = ConditioningConfig(
        kind="object_state", env_state_dim=DIM, weight=weight, feed_noise=feed_noise, keypoints=K
    )
    return tiny_config(variant, conditioning=conditioning)


def object_state_policy(variant: str = "ear_iar", **kw) -> ACoTPolicy:
    torch.manual_seed(0)
    return ACoTPolicy(object_state_config(variant, **kw))


def flow_draws(cfg, batch: int, seed: int = 5) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "noise": torch.randn(batch, cfg.action_horizon, cfg.action_dim, generator=g),
        "coarse_noise": torch.randn(batch, cfg.ref_horizon, cfg.action_dim, generator=g),
        "time": torch.rand(batch, generator=g),
    }


def grads_of(module: nn.Module) -> list[torch.Tensor]:
    return [p.grad for p in module.parameters() if p.grad is not None and p.grad.any()]


# ---------------------------------------------------------------------------------------------------------
# The environment-state head and its loss
# ---------------------------------------------------------------------------------------------------------


def reference_readout(policy: ACoTPolicy, obs) -> torch.Tensor:
    """The head written out per sample: softmax attention of the learned queries over the valid prefix
    tokens of the last layer's (head-averaged) keys and values, then the MLP."""
    prefix, cache = policy.encode_prefix(obs)
    head = policy.conditioning.state_head
    rows = []
    for i in range(obs.batch_size):
        valid = prefix.mask[i]
        k = cache.keys[-1, i].mean(0)[valid]  # [T_valid, d]
        v = cache.values[-1, i].mean(0)[valid]
        weights = torch.softmax(head.queries @ k.T / k.shape[-1] ** 0.5, dim=-1)  # [q, T_valid]
        rows.append(head.readout((weights @ v).flatten()))
    return torch.stack(rows)


def test_loss_adds_the_weighted_error_of_a_reference_readout():
    policy = object_state_policy(weight=0.5)
    cfg = policy.cfg
    obs = make_observation(cfg, batch=3)  # sample 0 has no second camera: its tokens are masked
    actions, coarse = make_targets(cfg, batch=3)
    env_state = torch.randn(3, DIM)
    out = policy.compute_loss(obs, actions, coarse, extras={"env_state": env_state})
    want = (reference_readout(policy, obs) - env_state).pow(2).mean(-1)
    torch.testing.assert_close(out["aux_per_sample"], want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["aux"], want.mean(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss"], out["action_flow"] + out["ear_flow"] + 0.5 * out["aux"])


def test_kind_none_is_the_official_model():
    cfg = tiny_config("ear_iar")
    policy = ACoTPolicy(cfg)
    assert type(policy.conditioning) is NoConditioning and not list(policy.conditioning.parameters())
    assert policy.vlm.vision.keypoints is None and "conditioning" not in policy.components()
    assert cfg.conditioning.extras == {} and cfg.conditioning.draws == {}
    obs = make_observation(cfg, batch=2)
    out = policy.compute_loss(obs, *make_targets(cfg, batch=2))
    assert out["aux"] is None and out["aux_per_sample"] is None
    assert policy.vlm(obs).keypoints is None
    assert "env_state" not in policy.eval().sample_actions(obs, 2, 2)


def test_the_head_trains_the_vision_tower_and_llm_but_not_the_suffix():
    policy = object_state_policy("ear_iar")
    cfg = policy.cfg
    obs = make_observation(cfg, batch=2)
    out = policy.compute_loss(obs, *make_targets(cfg, batch=2), extras={"env_state": torch.randn(2, DIM)})
    out["aux"].backward()
    # The point of the target: its gradient reaches the parts that read the cameras, keypoint net included.
    parts = policy.components()
    for part in ("vision", "llm"):
        assert any(grads_of(m) for m in parts[part]), part
    assert grads_of(policy.vlm.vision.keypoints)
    assert grads_of(policy.conditioning.state_head)
    # ... and nothing that only the suffix reads
    for module in (*parts["action_expert"], *parts["ear_expert"], policy.conditioning.state_feed):
        assert not grads_of(module)
    assert not grads_of(policy.conditioning.keypoint_feed)


def test_a_target_the_images_determine_is_learnt():
    """Each sample's front camera is dimmed by its own factor: the head must read that factor back out."""
    policy = object_state_policy("baseline", weight=1.0)
    cfg = policy.cfg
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
        out = policy.compute_loss(obs, actions, extras={"env_state": target})
        out["aux"].backward()
        optimizer.step()
        losses.append(out["aux"].item())
    assert losses[-1] < 0.1 * losses[0], losses[::10]


def test_sampling_returns_the_heads_estimate():
    policy = object_state_policy().eval()
    obs = make_observation(policy.cfg, batch=3)
    prefix, cache = policy.encode_prefix(obs)
    want = policy.conditioning.state_head(cache, prefix.mask)  # [b, e]
    out = policy.sample_actions(obs, 2, 2)
    assert out["env_state"].shape == (3, DIM)
    torch.testing.assert_close(out["env_state"], want)


# ---------------------------------------------------------------------------------------------------------
# What the suffix reads: the environment state and the keypoints
# ---------------------------------------------------------------------------------------------------------


def test_evaluation_feeds_the_detached_estimate_and_the_keypoints_to_both_streams():
    policy = object_state_policy().eval()
    cfg = policy.cfg
    obs = make_observation(cfg, batch=3)
    prefix, cache = policy.encode_prefix(obs)
    conditioning = policy.conditioning
    reading = conditioning.read(prefix.keypoints, cache, prefix.mask, {"env_state": torch.randn(3, DIM)})
    estimate = conditioning.state_head(cache, prefix.mask)
    inputs = reading.inputs
    assert set(inputs) == {"env_state", "keypoints"}
    torch.testing.assert_close(inputs["env_state"], estimate)  # not the given truth, and no noise
    assert not inputs["env_state"].requires_grad and estimate.requires_grad
    torch.testing.assert_close(inputs["keypoints"], prefix.keypoints)
    state, points = conditioning.state_feed, conditioning.keypoint_feed
    for name, head in (("action", policy.action_head), ("ear", policy.ear.head)):
        x, t = torch.randn(3, 4, cfg.action_dim), torch.rand(3)
        tokens, cond = head.embed(x, t)
        got_tokens, got_cond = policy.fed(name, (tokens, cond), inputs)
        e, k = inputs["env_state"], inputs["keypoints"]
        add_tokens = e @ state.to_tokens[name].weight.T + state.to_tokens[name].bias
        add_tokens = add_tokens + k @ points.to_tokens[name].weight.T + points.to_tokens[name].bias
        add_cond = e @ state.to_cond[name].weight.T + state.to_cond[name].bias
        add_cond = add_cond + k @ points.to_cond[name].weight.T + points.to_cond[name].bias
        torch.testing.assert_close(got_tokens, tokens + add_tokens[:, None])
        torch.testing.assert_close(got_cond, cond + add_cond)


def _sample(policy: ACoTPolicy, obs) -> dict[str, torch.Tensor]:
    cfg = policy.cfg
    g = torch.Generator().manual_seed(7)
    noise = torch.randn(obs.batch_size, cfg.action_horizon, cfg.action_dim, generator=g)
    coarse_noise = torch.randn(obs.batch_size, cfg.ref_horizon, cfg.action_dim, generator=g)
    return policy.sample_actions(obs, 2, 2, noise=noise, coarse_noise=coarse_noise)


def test_both_samplers_read_the_estimate():
    """Shifting the head's readout moves the coarse trajectory and the actions."""
    policy = object_state_policy().eval()
    obs = make_observation(policy.cfg, batch=3)
    before = _sample(policy, obs)
    with torch.no_grad():
        policy.conditioning.state_head.readout[-1].bias.add_(1.0)
    after = _sample(policy, obs)
    assert not torch.allclose(before["env_state"], after["env_state"])
    for key in ("coarse_actions", "actions"):
        assert not torch.allclose(before[key], after[key]), key


def test_both_samplers_read_the_keypoints():
    policy = object_state_policy().eval()
    obs = make_observation(policy.cfg, batch=3)
    before = _sample(policy, obs)
    with torch.no_grad():
        for name in ("action", "ear"):
            policy.conditioning.keypoint_feed.to_cond[name].weight.mul_(50.0)  # only the keypoints' share
    after = _sample(policy, obs)
    torch.testing.assert_close(before["env_state"], after["env_state"])
    for key in ("coarse_actions", "actions"):
        assert not torch.allclose(before[key], after[key]), key


def test_training_reads_the_true_state_and_evaluation_the_estimate():
    policy = object_state_policy()
    cfg = policy.cfg
    obs = make_observation(cfg, batch=3)
    actions, coarse = make_targets(cfg, batch=3)
    draws = flow_draws(cfg, 3)

    def flows(env_state):
        out = policy.compute_loss(obs, actions, coarse, **draws, extras={"env_state": env_state})
        return out["action_flow"], out["ear_flow"]

    first, second = torch.randn(3, DIM), torch.randn(3, DIM)
    assert all(a != b for a, b in zip(flows(first), flows(second)))  # training reads E itself, both streams
    policy.eval()  # validation and inference read the estimate: E only enters the aux loss
    assert flows(first) == flows(second)


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_flow_losses_do_not_train_the_estimate(variant):
    policy = object_state_policy(variant, feed_noise=0.3)
    cfg = policy.cfg
    obs = make_observation(cfg, batch=2)
    targets = make_targets(cfg, batch=2)
    for training in (True, False):  # in evaluation the estimate itself is fed: detached there
        policy.train(training).zero_grad(set_to_none=True)
        out = policy.compute_loss(obs, *targets, noise_draws=2, extras={"env_state": torch.randn(2, DIM)})
        flow = out["action_flow"] + (0 if out["ear_flow"] is None else out["ear_flow"])
        flow.backward(retain_graph=True)
        assert not grads_of(policy.conditioning.state_head), training  # only its own loss shapes the head ...
        assert policy.conditioning.state_feed.to_tokens["action"].weight.grad.abs().sum() > 0  # ... its use
        out["aux"].backward()
        assert grads_of(policy.conditioning.state_head)


def test_given_feed_noise_the_loss_uses_no_global_rng():
    """Training passes the sample-keyed draws (acot/train/data.py): the loss is then the same whatever the
    global RNG, and the fed state is truth + feed_noise * the draw."""
    policy = object_state_policy(feed_noise=0.4).train()
    cfg = policy.cfg
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    draws = flow_draws(cfg, 4)
    g = torch.Generator().manual_seed(9)
    extras = {"env_state": torch.randn(2, DIM, generator=g), "feed_noise": torch.randn(2, DIM, generator=g)}
    assert cfg.conditioning.draws == {"feed_noise": DIM}
    losses = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        losses.append(policy.compute_loss(obs, actions, coarse, 2, **draws, extras=extras)["loss"])
    torch.testing.assert_close(losses[0], losses[1], rtol=0, atol=0)
    prefix, cache = policy.encode_prefix(obs)
    fed = policy.conditioning.read(prefix.keypoints, cache, prefix.mask, extras).inputs["env_state"]
    torch.testing.assert_close(fed, extras["env_state"] + 0.4 * extras["feed_noise"])
    torch.manual_seed(3)
    without = policy.compute_loss(obs, actions, coarse, 2, **draws, extras={"env_state": extras["env_state"]})
    assert not torch.allclose(without["loss"], losses[0])  # drawn from the global RNG instead


def _synthetic_read(conditioning: nn.Module, cfg, batch: int, extras) -> tuple[torch.Tensor, torch.Tensor]:
    """(fed, estimated) environment state for a random one-layer cache (the head reads only the last layer)."""
    g = torch.Generator().manual_seed(0)
    shape = (1, batch, 1, 6, cfg.llm.head_dim)
    cache = KVCache(torch.randn(*shape, generator=g), torch.randn(*shape, generator=g))
    keypoints = torch.zeros(batch, len(cfg.image_keys) * K * 2)
    with torch.no_grad():
        reading = conditioning.read(keypoints, cache, torch.ones(batch, 6, dtype=torch.bool), extras)
    return reading.inputs["env_state"], reading.outputs["env_state"]


def test_the_feed_noise_is_drawn_in_training_only():
    policy = object_state_policy(feed_noise=0.3)
    cfg, conditioning = policy.cfg, policy.conditioning
    truth = torch.zeros(4000, DIM)
    fed, _ = _synthetic_read(conditioning.train(), cfg, 4000, {"env_state": truth})
    assert abs(fed.std().item() - 0.3) < 0.01 and abs(fed.mean().item()) < 0.01
    fed, estimate = _synthetic_read(conditioning.eval(), cfg, 4000, {"env_state": truth})
    assert torch.equal(fed, estimate) and estimate.abs().sum() > 0  # the estimate, not the (zero) truth
    # without a noise scale, training feeds the truth exactly
    fed, _ = _synthetic_read(
        object_state_policy(feed_noise=0.0).conditioning.train(), cfg, 8, {"env_state": truth[:8]}
    )
    assert torch.equal(fed, truth[:8])


def test_without_an_ear_only_the_action_stream_is_fed():
    conditioning = object_state_policy("baseline").conditioning
    for feed in (conditioning.state_feed, conditioning.keypoint_feed):
        assert feed.to_tokens.keys() == {"action"} and feed.to_cond.keys() == {"action"}
    assert object_state_policy("ear").conditioning.state_feed.to_tokens.keys() == {"action", "ear"}


def test_missing_or_misshapen_extras_are_rejected():
    policy = object_state_policy(feed_noise=0.3)
    cfg = policy.cfg
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    for extras in (None, {}, {"feed_noise": torch.zeros(2, DIM)}):
        with pytest.raises(
            ValueError, match=r"(?s)batch extra 'env_state' \[b, 5\].*got None.*environment_state"
        ):
            policy.compute_loss(obs, actions, coarse, extras=extras)
    with pytest.raises(ValueError, match=r"'env_state' \[b, 5\] = \[2, 5\], got \[2, 3\]"):
        policy.compute_loss(obs, actions, coarse, extras={"env_state": torch.zeros(2, 3)})
    with pytest.raises(ValueError, match=r"'env_state' \[b, 5\] = \[2, 5\], got \[3, 5\]"):
        policy.compute_loss(obs, actions, coarse, extras={"env_state": torch.zeros(3, DIM)})
    with pytest.raises(ValueError, match=r"'feed_noise' \[b, 5\] = \[2, 5\], got \[3, 5\]"):
        policy.compute_loss(
            obs, actions, coarse, extras={"env_state": torch.zeros(2, DIM), "feed_noise": torch.zeros(3, DIM)}
        )
    # the feed noise is optional (drawn when absent)
    out = policy.compute_loss(obs, actions, coarse, extras={"env_state": torch.zeros(2, DIM)})
    assert torch.isfinite(out["loss"])


def test_config_errors_name_the_fix():
    with pytest.raises(ValueError, match="env_state_dim.*kind=none"):
        ConditioningConfig(kind="object_state")
    with pytest.raises(ValueError, match="conditioning.kind='object_pose'.*Did you mean 'object_state'"):
        ConditioningConfig(kind="object_pose", env_state_dim=3)
    with pytest.raises(ValueError, match="conditioning.kind=none"):
        ConditioningConfig(kind="object_state", env_state_dim=3, weight=0.0)
    with pytest.raises(ValueError, match="feed_noise must be a number >= 0"):
        ConditioningConfig(kind="object_state", env_state_dim=3, feed_noise=-0.1)
    with pytest.raises(ValueError, match="keypoint_temperature=0.0.*must be > 0"):
        ConditioningConfig(kind="object_state", env_state_dim=3, keypoint_temperature=0.0)
    for field in ("keypoints", "keypoint_channels", "num_queries", "hidden"):
        with pytest.raises(ValueError, match=f"ConditioningConfig.{field} must be a positive integer"):
            ConditioningConfig(kind="object_state", env_state_dim=3, **{field: 0})
    c = ConditioningConfig(kind="object_state", env_state_dim=3)
    assert (c.keypoints, c.keypoint_channels, c.keypoint_temperature) == (16, 16, 2.0)  # the sim recipe's
    assert c.extras == {"env_state": 3} and c.draws == {}
    assert dataclasses.replace(c, feed_noise=0.2).draws == {"feed_noise": 3}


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
