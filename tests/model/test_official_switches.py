"""The switches that restore the official computation where acot deviates (docs/model.md), each against a
straightforward reference; the parity harness (test_parity_official.py) checks them against the official code."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from acot.model.config import FlowConfig, IARConfig, ModelConfig
from acot.model.flow import euler_sample, time_embedding
from acot.model.masks import padded_prefix_attention_mask, prefix_positions
from acot.model.official import official_glue_init
from acot.model.policy import ACoTPolicy
from tests.model.helpers import make_observation, tiny_config


def test_padded_prefix_rows_average_every_key_uniformly():
    mask = torch.tensor([[False, True, True, False]])  # leading and trailing padding
    q, k, v = torch.randn(1, 1, 4, 8), torch.randn(1, 1, 4, 8), torch.randn(1, 1, 4, 8)
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=padded_prefix_attention_mask(mask)[:, None])
    for row in (0, 3):  # no valid key: the official softmax over all-equal fills is uniform over all keys
        torch.testing.assert_close(out[0, 0, row], v[0, 0].mean(dim=0))
    valid = F.scaled_dot_product_attention(q[:, :, 1:3], k[:, :, 1:3], v[:, :, 1:3])
    torch.testing.assert_close(out[0, 0, 1:3], valid[0, 0])
    assert prefix_positions(mask, clamp=False).tolist() == [[-1, 0, 1, 1]]
    assert prefix_positions(mask).tolist() == [[0, 0, 1, 1]]


def test_official_iar_reads_the_prompt_padding():
    """acot's IAR ignores how far the prompt is padded; the official one (mask_padding=false) pools the padded
    tokens too, so padding the same prompts further moves its tokens."""
    for mask_padding in (True, False):
        cfg = tiny_config("iar", iar=IARConfig(num_heads=4, mask_padding=mask_padding))
        torch.manual_seed(0)
        policy = ACoTPolicy(cfg).eval()
        outs = []
        for length in (cfg.max_token_len, cfg.max_token_len + 8):
            obs = make_observation(dataclasses.replace(cfg, max_token_len=length), mask_camera=False)
            with torch.no_grad():
                prefix, cache = policy.encode_prefix(obs)
                outs.append(policy.iar(cache, prefix.mask))
        moved = (outs[0] - outs[1]).abs().max().item()
        assert (moved < 1e-6) if mask_padding else (moved > 1e-4), (mask_padding, moved)


def test_official_loss_counts_padded_steps():
    cfg = tiny_config("ear_iar")
    obs = make_observation(cfg)
    b = obs.batch_size
    g = torch.Generator().manual_seed(1)
    actions = torch.randn(b, cfg.action_horizon, cfg.action_dim, generator=g)
    coarse = torch.randn(b, cfg.ref_horizon, cfg.action_dim, generator=g)
    draws = {"noise": torch.randn_like(actions), "coarse_noise": torch.randn_like(coarse), "time": torch.rand(b)}
    pad = torch.zeros(b, cfg.action_horizon, dtype=torch.bool)
    pad[0, -2:] = True
    coarse_pad = torch.zeros(b, cfg.ref_horizon, dtype=torch.bool)
    coarse_pad[0, -1] = True
    losses = {}
    for masked in (True, False):
        c = dataclasses.replace(cfg, flow=FlowConfig(mask_padded_steps=masked))
        torch.manual_seed(0)
        policy = ACoTPolicy(c)
        with torch.no_grad():
            losses[masked] = policy.compute_loss(obs, actions, coarse, 1, pad, coarse_pad, **draws)
            losses["unpadded", masked] = policy.compute_loss(obs, actions, coarse, 1, None, None, **draws)
    torch.testing.assert_close(losses[False]["loss"], losses["unpadded", False]["loss"])  # masks ignored
    assert not torch.allclose(losses[True]["loss"], losses["unpadded", True]["loss"])  # masks applied


def test_float32_time_features_and_clock_are_the_official_arithmetic():
    t = torch.tensor([0.001, 0.37, 1.0])
    ours = time_embedding(t, 64, 4e-3, 4.0)
    official = time_embedding(t, 64, 4e-3, 4.0, precision="float32")
    # the reference: openpi's posemb_sincos in numpy float32, op for op
    fraction = np.linspace(0.0, 1.0, 32, dtype=np.float32)
    period = np.float32(4e-3) * (np.float32(4.0 / 4e-3) ** fraction)
    angles = t.numpy()[:, None] * (np.float32(1.0) / period * np.float32(2 * np.pi))[None]
    reference = np.concatenate([np.sin(angles), np.cos(angles)], axis=-1)
    np.testing.assert_allclose(official.numpy(), reference, atol=2e-4)  # float32 pow differs by library
    assert 1e-6 < (ours - official).abs().max() < 1e-3  # float32's rounding of angles up to ~1570 rad

    for precision, want in (("float64", [1.0 - i / 10 for i in range(10)]), ("float32", None)):
        seen = []
        euler_sample(lambda x, t, s=seen: s.append(t[0].item()) or torch.zeros_like(x), torch.zeros(1, 2, 3), 10,
                     precision)  # fmt: skip
        if want is None:  # the official while_loop: time += dt on a float32 clock
            clock, want = np.float32(1.0), []
            for _ in range(10):
                want.append(float(clock))
                clock = clock + np.float32(-0.1)
            assert seen != [float(np.float32(1.0 - i / 10)) for i in range(10)]  # it drifts
        assert seen == [float(np.float32(w)) for w in want]


def test_official_glue_init_gives_same_shaped_glue_the_same_values():
    cfg = dataclasses.replace(tiny_config("ear_iar"), ear_expert=tiny_config().action_expert)
    policy = ACoTPolicy(cfg)
    names = official_glue_init(policy)
    g = policy.guidance
    assert "guidance.explicit_attn" in names and "iar.extractor.q_proj" in names
    # explicit and implicit cross-attention have the same shapes here: identical, biases included
    for (na, a), (_, b) in zip(g.explicit_attn.named_parameters(), g.implicit_attn.named_parameters()):
        assert torch.equal(a, b), na
    assert g.explicit_attn.q_proj.bias.abs().sum() > 0  # biases are drawn too, not zero
    extractor = policy.iar.extractor
    assert torch.equal(extractor.q_proj.weight, extractor.k_proj.weight)  # [D, A] both, one key
    queries = extractor.query.queries
    assert torch.equal(queries[0], queries[-1]) and abs(queries.std().item() - 0.02) < 0.01
    kv = torch.cat([g.explicit_attn.k_proj.weight, g.explicit_attn.v_proj.weight])  # one kv_proj leaf, split
    assert not torch.equal(kv[: len(kv) // 2], kv[len(kv) // 2 :])


def test_switches_are_validated():
    with pytest.raises(ValueError, match="time_precision"):
        FlowConfig(time_precision="float16")
    with pytest.raises(ValueError, match="query_init_std"):
        IARConfig(query_init_std=0)
    with pytest.raises(ValueError, match="model.init is not set"):
        ModelConfig(init_glue="official")
    with pytest.raises(ValueError, match="init_glue"):
        ModelConfig(init="x", init_glue="shared")
