"""The auxiliary environment-state target: a reference readout, its place in the loss, what it trains, errors."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acot.model.config import AuxConfig
from acot.model.policy import ACoTPolicy
from tests.model.helpers import make_observation, make_targets, tiny_config

DIM = 5


def aux_config(variant: str = "ear_iar", weight: float = 0.5, kind: str = "env_state"):
    return tiny_config(variant, aux=AuxConfig(kind=kind, dim=DIM, weight=weight))


def reference_readout(policy: ACoTPolicy, obs) -> torch.Tensor:
    """The head written out per sample: softmax attention of the learned queries over the valid prefix
    tokens of the last layer's (head-averaged) keys and values, then the MLP."""
    prefix, cache = policy.encode_prefix(obs)
    head = policy.aux
    assert head.__class__.__name__ == "EnvStateHead"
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


@pytest.mark.parametrize("kind", ["env_state", "env_state_token", "env_state_guide"])
def test_a_target_the_images_determine_is_learnt(kind):
    """Each sample's front camera is dimmed by its own factor: the head must read that factor back out."""
    torch.manual_seed(0)
    cfg = aux_config("baseline", weight=1.0, kind=kind)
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


def test_the_estimate_token_is_regressed_and_conditions_the_actions():
    torch.manual_seed(0)
    cfg = aux_config("ear_iar", weight=1.0, kind="env_state_token")
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=3)
    prefix = policy.vlm(obs)
    plain = ACoTPolicy(dataclasses.replace(cfg, aux=AuxConfig())).vlm(obs)
    assert prefix.estimate.shape == (3, DIM) and prefix.tokens.shape[1] == plain.tokens.shape[1] + 1
    assert prefix.mask[:, -1].all()
    # The estimator written out for one sample: attention of the queries over that sample's valid image tokens.
    est = policy.vlm.estimator
    images = torch.stack([obs.images[k] for k in cfg.image_keys], dim=1)
    tokens = policy.vlm.projector(policy.vlm.vision(images.flatten(0, 1))).reshape(3, -1, cfg.llm.width)
    valid = torch.stack([obs.image_masks[k] for k in cfg.image_keys], 1).repeat_interleave(
        tokens.shape[1] // len(cfg.image_keys), 1
    )
    i, h = 0, est.num_heads  # sample 0 has its wrist camera masked
    k, v = est.k_proj(tokens[i][valid[i]]), est.v_proj(tokens[i][valid[i]])
    split = lambda x: x.unflatten(-1, (h, -1)).transpose(0, 1)  # noqa: E731  [h, m, w / h]
    attn = torch.softmax(split(est.queries) @ split(k).transpose(1, 2) / (cfg.llm.width // h) ** 0.5, -1)
    want = est.readout((attn @ split(v)).transpose(0, 1).flatten())
    torch.testing.assert_close(prefix.estimate[0], want, rtol=1e-4, atol=1e-5)
    # The loss regresses that estimate; and the actions depend on it (through the token).
    actions, coarse = make_targets(cfg, batch=3)
    env_state = torch.randn(3, DIM)
    out = policy.compute_loss(obs, actions, coarse, env_state=env_state)
    torch.testing.assert_close(out["aux_per_sample"], (prefix.estimate - env_state).pow(2).mean(-1))
    noise = torch.randn(3, cfg.action_horizon, cfg.action_dim)
    before = policy.sample_actions(obs, 2, 2, noise=noise)["actions"]
    with torch.no_grad():
        est.token_proj.bias.add_(1.0)
    assert not torch.allclose(before, policy.sample_actions(obs, 2, 2, noise=noise)["actions"])
    assert "aux" in policy.components()


def test_teacher_forcing_puts_the_true_state_in_the_forced_samples_tokens():
    torch.manual_seed(0)
    cfg = tiny_config("ear_iar", aux=AuxConfig(kind="env_state_token", dim=DIM, teacher_forcing=0.5))
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=3)
    truth, forced = torch.randn(3, DIM), torch.tensor([True, False, True])
    free = policy.vlm(obs)
    taught = policy.vlm(obs, (truth, forced))
    proj = policy.vlm.estimator.token_proj
    # The estimate (what the loss regresses) is the same either way; only the forced samples' tokens change.
    torch.testing.assert_close(taught.estimate, free.estimate)
    torch.testing.assert_close(taught.tokens[forced, -1], proj(truth[forced]))
    torch.testing.assert_close(taught.tokens[~forced, -1], free.tokens[~forced, -1])
    torch.testing.assert_close(taught.tokens[:, :-1], free.tokens[:, :-1])
    # compute_loss routes the mask: the forced samples' action loss differs from the free run's, the others' not.
    actions, coarse = make_targets(cfg, batch=3)
    common = dict(noise=torch.randn(3, *actions.shape[1:]), time=torch.rand(3), env_state=truth)
    common["coarse_noise"] = torch.randn(3, *coarse.shape[1:])
    a = policy.compute_loss(obs, actions, coarse, **common)["action_flow_per_sample"]
    b = policy.compute_loss(obs, actions, coarse, env_state_forced=forced, **common)["action_flow_per_sample"]
    torch.testing.assert_close(a[~forced], b[~forced])
    assert not torch.allclose(a[forced], b[forced])


def guide_policy(variant: str = "ear_iar", noise: float = 0.0) -> ACoTPolicy:
    torch.manual_seed(0)
    return ACoTPolicy(tiny_config(variant, aux=AuxConfig(kind="env_state_guide", dim=DIM, feed_noise=noise)))


def test_the_guide_estimate_is_added_to_the_action_and_ear_streams():
    policy = guide_policy().eval()
    obs = make_observation(policy.cfg, batch=3)
    prefix, cache = policy.encode_prefix(obs)
    estimate = policy.aux(prefix.estimate, cache, prefix.mask)  # [b, e], the env_state head's readout
    feed = policy.feed
    assert torch.equal(feed.prepare(estimate), estimate)  # no noise outside training
    for name, head in (("action", policy.action_head), ("ear", policy.ear.head)):
        x, t = torch.randn(3, 4, policy.cfg.action_dim), torch.rand(3)
        tokens, cond = head.embed(x, t)
        got_tokens, got_cond = policy.fed(name, (tokens, cond), {"env_state": estimate})
        lin_t, lin_c = feed.to_tokens[name], feed.to_cond[name]
        torch.testing.assert_close(got_tokens, tokens + (estimate @ lin_t.weight.T + lin_t.bias)[:, None])
        torch.testing.assert_close(got_cond, cond + estimate @ lin_c.weight.T + lin_c.bias)
    # Both samplers read it: shifting the estimate's readout moves the coarse trajectory and the actions.
    noise = torch.randn(3, policy.cfg.action_horizon, policy.cfg.action_dim)
    coarse_noise = torch.randn(3, policy.cfg.ref_horizon, policy.cfg.action_dim)
    before = policy.sample_actions(obs, 2, 2, noise=noise, coarse_noise=coarse_noise)
    with torch.no_grad():
        policy.aux.readout[-1].bias.add_(1.0)
    after = policy.sample_actions(obs, 2, 2, noise=noise, coarse_noise=coarse_noise)
    for key in ("coarse_actions", "actions"):
        assert not torch.allclose(before[key], after[key]), key
    assert feed in policy.components()["aux"]


@pytest.mark.parametrize("variant", ["baseline", "ear", "iar", "ear_iar"])
def test_the_flow_losses_do_not_train_the_guide_estimate(variant):
    policy = guide_policy(variant, noise=0.3)
    obs = make_observation(policy.cfg, batch=2)
    out = policy.compute_loss(
        obs, *make_targets(policy.cfg, batch=2), noise_draws=2, env_state=torch.randn(2, DIM)
    )
    flow = out["action_flow"] + (0 if out["ear_flow"] is None else out["ear_flow"])
    flow.backward(retain_graph=True)
    # The estimate is detached where it is fed: only its own loss shapes the head ...
    assert all(p.grad is None or not p.grad.any() for p in policy.aux.parameters())
    assert policy.feed.to_tokens["action"].weight.grad.abs().sum() > 0  # ... while the flow trains its use
    out["aux"].backward()
    assert any(p.grad is not None and p.grad.any() for p in policy.aux.parameters())


def test_given_feed_noise_the_loss_uses_no_global_rng():
    """Training passes the sample-keyed draws (acot/train/data.py): the loss is then the same whatever the
    global RNG, and the fed state is truth + feed_noise * the draw."""
    torch.manual_seed(0)
    cfg = tiny_config(aux=AuxConfig(kind="env_state_guide", dim=DIM, feed_source="truth", feed_noise=0.4))
    policy = ACoTPolicy(cfg).train()
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    g = torch.Generator().manual_seed(5)
    draws = {
        "noise": torch.randn(4, cfg.action_horizon, cfg.action_dim, generator=g),
        "coarse_noise": torch.randn(4, cfg.ref_horizon, cfg.action_dim, generator=g),
        "time": torch.rand(4, generator=g),
        "env_state": torch.randn(2, DIM, generator=g),
        "feed_noise": torch.randn(2, DIM, generator=g),
    }
    losses = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        losses.append(policy.compute_loss(obs, actions, coarse, 2, **draws)["loss"])
    torch.testing.assert_close(losses[0], losses[1], rtol=0, atol=0)
    truth = draws["env_state"]
    fed = policy.feed.prepare(torch.zeros(2, DIM), truth, draws["feed_noise"])
    torch.testing.assert_close(fed, truth + 0.4 * draws["feed_noise"])
    torch.manual_seed(3)
    without = policy.compute_loss(
        obs, actions, coarse, 2, **{k: v for k, v in draws.items() if k != "feed_noise"}
    )
    assert not torch.allclose(without["loss"], losses[0])  # else drawn from the global RNG, as before
    with pytest.raises(ValueError, match=r"feed_noise must be \[b, aux.dim\]"):
        policy.compute_loss(obs, actions, coarse, 2, **{**draws, "feed_noise": torch.zeros(3, DIM)})
    plain = ACoTPolicy(tiny_config()).train()  # no fed state, so no noise for it
    with pytest.raises(ValueError, match="needs model.aux.kind=env_state_guide"):
        plain.compute_loss(
            obs, actions, coarse, 2, **{k: draws[k] for k in ("noise", "coarse_noise", "time", "feed_noise")}
        )


def test_the_guide_feed_noise_is_drawn_in_training_only():
    feed = guide_policy(noise=0.3).feed
    estimate = torch.zeros(20000, DIM)
    fed = feed.train().prepare(estimate)
    assert abs(fed.std().item() - 0.3) < 0.01 and abs(fed.mean().item()) < 0.01
    assert torch.equal(feed.eval().prepare(estimate), estimate)
    assert guide_policy("baseline").feed.to_tokens.keys() == {"action"}  # no EAR stream to feed


def test_feed_source_truth_trains_on_the_true_state_and_infers_from_the_estimate():
    torch.manual_seed(0)
    cfg = tiny_config("ear_iar", aux=AuxConfig(kind="env_state_guide", dim=DIM, feed_source="truth"))
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=3)
    actions, coarse = make_targets(cfg, batch=3)
    draws = dict(noise=torch.randn(3, *actions.shape[1:]), coarse_noise=torch.randn(3, *coarse.shape[1:]))
    draws["time"] = torch.rand(3)

    def flows(env_state):
        out = policy.compute_loss(obs, actions, coarse, env_state=env_state, **draws)
        return out["action_flow"], out["ear_flow"]

    first, second = torch.randn(3, DIM), torch.randn(3, DIM)
    assert all(a != b for a, b in zip(flows(first), flows(second)))  # training reads E itself
    policy.eval()  # validation and inference read the estimate: E only enters the aux loss
    assert flows(first) == flows(second)


@pytest.mark.parametrize("kind", ["env_state", "env_state_token", "env_state_guide"])
def test_sampling_returns_the_heads_estimate(kind):
    torch.manual_seed(0)
    policy = ACoTPolicy(aux_config(kind=kind)).eval()
    obs = make_observation(policy.cfg, batch=3)
    prefix, cache = policy.encode_prefix(obs)
    want = policy.aux(prefix.estimate, cache, prefix.mask)  # [b, e]
    out = policy.sample_actions(obs, 2, 2)
    torch.testing.assert_close(out["env_state"], want)
    assert "env_state" not in ACoTPolicy(tiny_config("ear_iar")).eval().sample_actions(obs, 2, 2)


def test_errors_name_the_fix():
    with pytest.raises(ValueError, match="aux.dim"):
        AuxConfig(kind="env_state")
    with pytest.raises(ValueError, match="aux.kind"):
        AuxConfig(kind="object_pose")
    with pytest.raises(ValueError, match="aux.kind=none"):
        AuxConfig(kind="env_state", dim=3, weight=0.0)
    with pytest.raises(ValueError, match="needs aux.kind=env_state_token"):
        AuxConfig(kind="env_state", dim=3, teacher_forcing=0.5)
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        AuxConfig(kind="env_state_token", dim=3, teacher_forcing=1.0)
    with pytest.raises(ValueError, match="needs aux.kind=env_state_guide"):
        AuxConfig(kind="env_state", dim=3, feed_noise=0.3)
    with pytest.raises(ValueError, match=">= 0"):
        AuxConfig(kind="env_state_guide", dim=3, feed_noise=-0.1)
    with pytest.raises(ValueError, match="needs aux.kind=env_state_guide"):
        AuxConfig(kind="env_state", dim=3, feed_source="truth")
    with pytest.raises(ValueError, match="feed_source"):
        AuxConfig(kind="env_state_guide", dim=3, feed_source="oracle")
    cfg = aux_config()
    policy = ACoTPolicy(cfg)
    obs = make_observation(cfg, batch=2)
    actions, coarse = make_targets(cfg, batch=2)
    with pytest.raises(ValueError, match="observation.environment_state"):
        policy.compute_loss(obs, actions, coarse)
    with pytest.raises(ValueError, match=r"\[2, 5\]"):
        policy.compute_loss(obs, actions, coarse, env_state=torch.zeros(2, 3))
