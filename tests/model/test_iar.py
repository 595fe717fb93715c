"""IAR extractors: shapes, padding, grouped projectors, official parameter counts."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from acot.model.config import IARConfig, ModelConfig
from acot.model.gemma import KVCache
from acot.model.iar import ImplicitActionReasoner
from acot.model.presets import tiny


def _cfg(extractor: str, **iar) -> ModelConfig:
    base = tiny()
    llm = dataclasses.replace(base.llm, depth=6)
    expert = dataclasses.replace(base.action_expert, depth=6)
    return dataclasses.replace(
        base, llm=llm, ear_expert=expert, action_expert=expert, iar=IARConfig(extractor=extractor, **iar)
    )


def _cache(cfg: ModelConfig, b: int = 2, t: int = 7, seed: int = 0) -> KVCache:
    g = torch.Generator().manual_seed(seed)
    shape = (cfg.llm.depth, b, cfg.llm.num_kv_heads, t, cfg.llm.head_dim)
    return KVCache(torch.randn(*shape, generator=g), torch.randn(*shape, generator=g))


@pytest.mark.parametrize("extractor", ["downsample", "learnable_queries", "attention_pooling"])
def test_extractors_ignore_padding(extractor):
    torch.manual_seed(0)
    cfg = _cfg(extractor, num_queries=3)
    iar = ImplicitActionReasoner(cfg)
    cache = _cache(cfg)
    mask = torch.tensor([[True] * 7, [True] * 4 + [False] * 3])
    z = iar(cache, mask)
    assert z.shape == (2, cfg.llm.depth, cfg.action_expert.width)
    keys, values = cache.keys.clone(), cache.values.clone()
    keys[:, 1, :, 4:] = 50.0
    values[:, 1, :, 4:] = -50.0
    torch.testing.assert_close(iar(KVCache(keys, values), mask), z)
    assert not torch.allclose(iar(KVCache(keys, values), torch.ones_like(mask)), z)


def test_projectors_are_shared_within_groups_of_layers():
    torch.manual_seed(0)
    cfg = _cfg("downsample", projector_group_size=3)
    iar = ImplicitActionReasoner(cfg)
    ex = iar.extractor
    assert ex.q_proj.weight.shape == (2, cfg.llm.head_dim, cfg.llm.head_dim // 2)  # 6 layers / 3 = 2 sets
    with torch.no_grad():
        ex.query.queries.copy_(ex.query.queries[:1].expand_as(ex.query.queries))  # same query for every layer
    cache = _cache(cfg)
    same = KVCache(cache.keys[:1].expand_as(cache.keys), cache.values[:1].expand_as(cache.values))
    z = iar(same, torch.ones(2, 7, dtype=torch.bool))  # identical inputs on every layer
    torch.testing.assert_close(z[:, 1], z[:, 0])
    torch.testing.assert_close(z[:, 2], z[:, 0])
    assert not torch.allclose(z[:, 3], z[:, 0])  # next group, other projectors


def test_official_downsample_extractor_size():
    """18 layers, groups of 3, q/k/v 256 -> 128, out 128 -> 1024, one learned 256-d query per layer."""
    cfg = dataclasses.replace(ModelConfig(), variant="iar")
    with torch.device("meta"):
        iar = ImplicitActionReasoner(cfg)
    assert (
        sum(p.numel() for p in iar.parameters()) == 6 * (3 * (256 * 128 + 128) + 128 * 1024 + 1024) + 18 * 256
    )


def test_ratio_sets_the_attention_width():
    cfg = _cfg("downsample", kv_downsample_ratio=4, num_heads=2)
    assert ImplicitActionReasoner(cfg).extractor.q_proj.weight.shape[-1] == cfg.llm.head_dim // 4
    with pytest.raises(ValueError, match="divisible by iar.num_heads"):
        _cfg("downsample", kv_downsample_ratio=8, num_heads=8)  # 32 / 8 = 4 dims for 8 heads


@pytest.mark.parametrize("extractor", ["downsample", "learnable_queries", "attention_pooling"])
def test_flops_of_inference_can_be_counted(extractor):
    # benchmarks/model_speed.py counts FLOPs with FlopCounterMode, whose module hooks reject a tensor that
    # requires grad without a grad_fn, e.g. a view of the learned queries taken under no_grad.
    from torch.utils.flop_counter import FlopCounterMode

    iar = ImplicitActionReasoner(_cfg(extractor))
    cache = _cache(_cfg(extractor))
    mask = torch.ones(2, 7, dtype=torch.bool)
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        iar(cache, mask)
    assert counter.get_total_flops() > 0


def test_query_counts_default_to_the_official_ones():
    """num_queries=None: one learned query per layer for downsample, eight for learnable_queries (the
    official counts); a set num_queries overrides both."""
    assert IARConfig().num_queries is None and IARConfig().queries == 1
    assert IARConfig(extractor="learnable_queries").queries == 8
    assert IARConfig(extractor="attention_pooling").queries == 1
    assert IARConfig(num_queries=3).queries == 3
    assert IARConfig(extractor="learnable_queries", num_queries=3).queries == 3
    with pytest.raises(ValueError, match="num_queries must be a positive integer"):
        IARConfig(num_queries=0)
    for extractor, num_queries, count in [
        ("downsample", None, 1),
        ("learnable_queries", None, 8),
        ("downsample", 3, 3),
    ]:
        cfg = _cfg(extractor, num_queries=num_queries)
        queries = ImplicitActionReasoner(cfg).extractor.query.queries
        assert queries.shape == (cfg.llm.depth, count, cfg.llm.head_dim), extractor
