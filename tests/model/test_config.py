"""Config validation, presets and the plain-dict (Hydra) boundary."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from acot.model.config import (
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


def test_vision_stem_choices_are_validated():
    from acot.model.config import VisionConfig

    with pytest.raises(ValueError, match="Did you mean 'conv'"):
        VisionConfig(stem="cnv")
    with pytest.raises(ValueError, match="must be a power of 2"):
        VisionConfig(stem="conv", patch_size=14)
    assert VisionConfig(stem="conv", patch_size=16).stem == "conv"
    with pytest.raises(ValueError, match="vision.keypoints=-1"):
        VisionConfig(keypoints=-1)
    with pytest.raises(ValueError, match="stem_channels must be a positive integer"):
        VisionConfig(stem="conv", patch_size=16, stem_channels=0)
    with pytest.raises(ValueError, match="Did you mean 'summary'"):
        VisionConfig(keypoints=16, keypoint_readout="sumary")
    with pytest.raises(ValueError, match="keypoint_channels must be a positive integer"):
        VisionConfig(keypoints=16, keypoint_channels=0)
    with pytest.raises(ValueError, match="Did you mean 'raw'"):
        VisionConfig(keypoints=16, keypoint_heat="rwa")
    with pytest.raises(ValueError, match="initial softmax temperature must be > 0"):
        VisionConfig(keypoints=16, keypoint_temperature=0.0)
