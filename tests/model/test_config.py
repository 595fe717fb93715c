"""Config validation, presets and the plain-dict (Hydra) boundary."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from acot.model.config import (
    ConditioningConfig,
    GemmaConfig,
    IARConfig,
    ModelConfig,
    model_config_from_dict,
    model_config_to_dict,
)
from acot.model.presets import PRESETS, get_preset

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs" / "model"


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"action_horizon": 0}, "action_horizon must be a positive integer"),
        ({"ref_horizon": 0}, "ref_horizon must be a positive integer"),
        ({"variant": "ear_iat"}, "did you mean 'ear_iar'"),
        ({"state_mode": "continous"}, "did you mean 'continuous'"),
        ({"iar": IARConfig(projector_group_size=4)}, "projector_group_size=4 must divide llm.depth=18"),
        ({"iar": IARConfig(kv_downsample_ratio=3)}, "must divide llm.head_dim=256"),
        ({"ear_expert": GemmaConfig(width=1024, mlp_dim=4096, head_dim=128)}, "set ear_expert.head_dim=256"),
        ({"image_size": 100}, "multiple of vision.patch_size=14"),
        ({"image_keys": ()}, "image_keys"),
    ],
)
def test_bad_configs_say_how_to_fix(changes, message):
    with pytest.raises(ValueError, match=f"(?i){message}"):
        dataclasses.replace(ModelConfig(), **changes)


def test_unknown_extractor_suggests_the_closest():
    with pytest.raises(ValueError, match="Did you mean 'downsample'"):
        IARConfig(extractor="downsampel")


def test_group_size_is_only_checked_when_the_iar_exists():
    cfg = dataclasses.replace(ModelConfig(), variant="ear", iar=IARConfig(projector_group_size=4))
    assert not cfg.uses_iar


def test_from_dict_applies_nested_overrides_to_a_preset():
    cfg = model_config_from_dict(
        {"preset": "small", "variant": "ear", "iar": {"kv_downsample_ratio": 4}, "freeze": {"llm": True}}
    )
    small = get_preset("small")
    assert cfg == dataclasses.replace(
        small,
        variant="ear",
        iar=dataclasses.replace(small.iar, kv_downsample_ratio=4),
        freeze=dataclasses.replace(small.freeze, llm=True),
    )
    assert model_config_from_dict({"preset": "tiny", "image_keys": ["a", "b", "c"]}).image_keys == (
        "a",
        "b",
        "c",
    )


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"preset": "smal"}, "Did you mean 'small'"),
        ({"preset": "tiny", "varaint": "ear"}, "unknown model config key 'varaint'. Did you mean 'variant'"),
        ({"preset": "tiny", "iar": {"kv_ratio": 2}}, "'iar.kv_ratio'"),
        ({"preset": "tiny", "iar": 3}, "is a section"),
        ({"preset": "tiny", "iar": {"projector_group_size": 2}}, "must divide llm.depth=3"),
    ],
)
def test_from_dict_errors(overrides, message):
    with pytest.raises(ValueError, match=message):
        model_config_from_dict(overrides)


@pytest.mark.parametrize("name", list(PRESETS))
def test_presets_round_trip_through_json(name):
    cfg = get_preset(name)
    assert model_config_from_dict(json.loads(json.dumps(model_config_to_dict(cfg)))) == cfg


def test_benchmark_fields_are_plain_top_level_and_revalidated():
    cfg = dataclasses.replace(
        get_preset("small"), action_dim=7, action_horizon=16, ref_horizon=8, state_dim=9
    )
    assert (cfg.action_dim, cfg.action_horizon, cfg.ref_horizon, cfg.state_dim) == (7, 16, 8, 9)
    with pytest.raises(ValueError):
        dataclasses.replace(cfg, action_horizon=0)


def test_tiny_depth_is_divisible_by_three():
    assert get_preset("tiny").llm.depth % 3 == 0


@pytest.mark.parametrize("name", list(PRESETS))
def test_hydra_yaml_selects_the_preset(name):
    node = OmegaConf.to_container(OmegaConf.load(CONFIG_DIR / f"{name}.yaml"), resolve=True)
    assert model_config_from_dict(node) == get_preset(name)


def test_removed_options_are_rejected_by_name():
    """model.aux and the vision keypoint / stem options are gone (model.conditioning replaces them): a stale
    override fails naming the key instead of being ignored."""
    with pytest.raises(ValueError, match="unknown model config key 'aux'"):
        model_config_from_dict({"preset": "tiny", "aux": {"kind": "env_state_guide"}})
    for key in ("keypoints", "keypoint_feed", "keypoint_readout", "keypoint_heat", "stem", "stem_channels"):
        with pytest.raises(ValueError, match=f"unknown model config key 'vision.{key}'"):
            model_config_from_dict({"preset": "tiny", "vision": {key: 1}})
    with pytest.raises(ValueError, match="unknown model config key 'agp.skip'"):
        model_config_from_dict({"preset": "tiny", "agp": {"skip": True}})


def test_conditioning_from_dict_and_its_prefix_token():
    cfg = model_config_from_dict(
        {"preset": "tiny", "conditioning": {"kind": "object_state", "env_state_dim": 3, "feed_noise": 0.3}}
    )
    assert cfg.conditioning == ConditioningConfig(kind="object_state", env_state_dim=3, feed_noise=0.3)
    tiny = get_preset("tiny")
    assert tiny.conditioning == ConditioningConfig()  # the presets are the official model
    assert cfg.image_tokens == tiny.image_tokens + 1 == (32 // 8) ** 2 + 1  # the keypoint summary token
    assert model_config_from_dict(json.loads(json.dumps(model_config_to_dict(cfg)))) == cfg
    with pytest.raises(ValueError, match="env_state_dim"):
        model_config_from_dict({"preset": "tiny", "conditioning": {"kind": "object_state"}})


def test_init_and_its_allowances():
    cfg = model_config_from_dict(
        {"preset": "tiny", "init": "/ckpt/pi05", "init_allow": ["missing", "shape_mismatch"]}
    )
    assert cfg.init == "/ckpt/pi05" and cfg.init_allow == ("missing", "shape_mismatch")
    assert model_config_from_dict(json.loads(json.dumps(model_config_to_dict(cfg)))) == cfg
    assert ModelConfig().init is None and ModelConfig().init_allow == ()
    with pytest.raises(
        ValueError, match=r"\['mismatch'\] not in \('missing', 'shape_mismatch', 'unexpected'\)"
    ):
        dataclasses.replace(ModelConfig(), init="/ckpt", init_allow=("missing", "mismatch"))
    with pytest.raises(ValueError, match="model.init, which is not set"):
        dataclasses.replace(ModelConfig(), init_allow=("missing",))
