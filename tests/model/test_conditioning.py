"""The conditioning extension (acot/model/conditioning.py, acot/model/keypoints.py): `none` is the official
model; `object_state` adds spatial-softmax keypoints (a summary token per camera in the prefix, their
coordinates fed to the suffix) and an environment-state head whose loss is added with `weight` and whose
value the suffix reads (the true E + feed noise in training, the detached estimate otherwise)."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from torch import nn

from acot.model.conditioning import NoConditioning
from acot.model.config import ConditioningConfig
from acot.model.gemma import KVCache
from acot.model.policy import ACoTPolicy
from tests.model.helpers import VARIANTS, make_observation, make_targets, tiny_config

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
