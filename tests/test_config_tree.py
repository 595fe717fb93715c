"""The Hydra tree: benchmarks x recipes compose into valid typed configs, every typed field takes its plain
path, and the recipes say what they are meant to (the embedded default unchanged, the official fine-tuning)."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from acot.configs import from_dict
from acot.data.spec import ChunkSpec
from acot.model.config import ModelConfig
from acot.train.config import RayConfig, TrainConfig
from pipelines.cli import compose, main
from pipelines.common import dataset_spec, model_config, plain

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
BENCHMARKS = sorted(p.stem for p in (CONFIGS / "benchmark").glob("*.yaml"))
RECIPES = sorted(p.stem for p in (CONFIGS / "recipe").glob("*.yaml"))
# benchmark -> the recipes meant to train on it (every other pair is either refused or not a combination)
WORKS = {
    "sim": ["sim", "sim_plain", "smoke", "sim_lift"],
    "sim_lift": ["sim_lift", "sim", "sim_plain", "smoke"],
    "libero": ["libero", "official", "sim_plain"],
    "libero_plus": ["libero_plus", "official"],
    "vlabench": ["vlabench", "official"],
    "agibot_g1": ["agibot_g1", "real", "official"],
}
NEEDS_ENV_STATE = ["sim", "sim_lift", "smoke"]  # recipes whose conditioning trains on the environment state


def typed(overrides: list[str]):
    cfg = compose(overrides)
    spec = dataset_spec(cfg)
    return cfg, spec, model_config(cfg, spec, 9), from_dict(TrainConfig, plain(cfg.train), "train")


def test_every_benchmark_and_recipe_is_listed():
    assert sorted(WORKS) == BENCHMARKS
    assert {r for rs in WORKS.values() for r in rs} == set(RECIPES)


@pytest.mark.parametrize("benchmark, recipe", [(b, r) for b, rs in WORKS.items() for r in rs])
def test_pairs_meant_to_work_compose_and_validate(benchmark, recipe):
    cfg, spec, model, train = typed([f"benchmark={benchmark}", f"recipe={recipe}"])
    assert cfg.recipe == recipe
    assert (model.action_horizon, model.ref_horizon) == (spec.chunk.action_horizon, spec.chunk.ref_horizon)
    # the benchmark's action dims, padded with zeros to pi0.5's 32 by the official recipes (VLABench unpadded)
    padded = recipe in ("official", "libero", "libero_plus", "real", "agibot_g1")
    assert model.action_dim == (32 if padded else spec.action_space.dim)
    assert model.image_keys == spec.features.image_features
    ray = from_dict(RayConfig, plain(cfg.ray), "ray")
    train.batch_layout(ray.num_workers)  # the global batch splits over the workers


@pytest.mark.parametrize("benchmark", BENCHMARKS)
def test_each_benchmark_defaults_to_its_own_recipe(benchmark):
    assert compose([f"benchmark={benchmark}"]).recipe == benchmark


@pytest.mark.parametrize(
    "benchmark, recipe",
    [(b, r) for b in BENCHMARKS if b not in ("sim", "sim_lift") for r in NEEDS_ENV_STATE],
)
def test_a_recipe_needing_environment_state_is_refused_on_data_without_it(benchmark, recipe):
    with pytest.raises(
        ValueError, match=rf"recipe {recipe} .*benchmark {benchmark} does not record.*recipe=sim_plain"
    ):
        typed([f"benchmark={benchmark}", f"recipe={recipe}"])


def test_the_embedded_recipe_is_the_embedded_default():
    """`sim` trains what configs/train/default.yaml + benchmark/sim.yaml's model section did (byte-identical
    policies: docs/experiments/sim-log.md), and `sim_plain` is the same without the conditioning."""
    cfg, _, model, train = typed([])
    assert cfg.recipe == "sim" and cfg.model.preset == "small"
    assert (train.steps, train.global_batch_size, train.noise_draws, train.seed) == (2300, 32, 2, 0)
    assert (train.log_every, train.eval_every, train.checkpoint.every, train.checkpoint.keep_last) == (
        10,
        400,
        400,
        2,
    )
    o = train.optim
    assert (o.lr, o.schedule, o.warmup_steps, o.min_lr_ratio, o.betas, o.weight_decay) == (
        1e-3,
        "cosine",
        100,
        0.1,
        (0.9, 0.95),
        1e-10,
    )
    d = train.data
    assert (d.state_dropout, d.task_sampling, d.val_fraction, d.val_samples, d.loader_workers) == (
        0.2,
        "tasks",
        0.1,
        64,
        1,
    )
    assert train.ema_decay == 0.999 and d.augment.enabled
    ray = from_dict(RayConfig, plain(cfg.ray), "ray")
    assert (ray.num_workers, ray.cpus_per_worker, ray.use_gpu, ray.parallel, ray.max_failures) == (
        2,
        1.0,
        False,
        "ddp",
        1,
    )
    c = model.conditioning
    assert (
        c.kind,
        c.env_state_dim,
        c.feed_noise,
        c.keypoints,
        c.keypoint_channels,
        c.keypoint_temperature,
    ) == (
        "object_state",
        6,
        0.4,
        16,
        16,
        2.0,
    )
    assert (model.variant, model.state_mode, model.llm.width, model.vision.patch_size) == (
        "ear_iar",
        "continuous",
        128,
        16,
    )
    _, _, plain_model, plain_train = typed(["recipe=sim_plain"])
    assert plain_model.conditioning.kind == "none" and plain_train == train
    assert dataclasses.replace(plain_model, conditioning=model.conditioning) == model


@pytest.mark.parametrize(
    "benchmark, steps",
    [("libero", 51_000), ("libero_plus", 101_000), ("vlabench", 61_000), ("agibot_g1", 51_000)],
)
def test_official_recipes_follow_the_paper(benchmark, steps):
    cfg, _, model, train = typed([f"benchmark={benchmark}"])
    o = train.optim
    assert (o.lr, o.betas, o.eps, o.weight_decay, o.clip_grad_norm) == (5e-5, (0.9, 0.95), 1e-8, 1e-10, 1.0)
    assert (o.schedule, o.warmup_steps) == ("constant", 10_000)
    assert (train.steps, train.global_batch_size, train.ema_decay, train.noise_draws) == (
        steps,
        128,
        0.999,
        1,
    )
    assert train.data.augment.enabled and train.data.state_dropout == 0.0
    assert cfg.model.preset == "full" and model.llm.width == 2048 and model.vision.width == 1152
    assert model.freeze.llm and model.freeze.embedder and not model.freeze.vision
    assert model.conditioning.kind == "none" and model.init is None  # the user names the pi0.5 checkpoint
    assert model.action_dim == (7 if benchmark == "vlabench" else 32)
    assert from_dict(RayConfig, plain(cfg.ray), "ray").use_gpu


def _leaf_paths(cls: type, prefix: str) -> list[tuple[str, typing.Any]]:
    """(dotted path, default) of every leaf field of a dataclass tree."""
    out = []
    hints = typing.get_type_hints(cls)
    instance = (
        cls()
        if all(
            f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING
            for f in dataclasses.fields(cls)
        )
        else None
    )
    for f in dataclasses.fields(cls):
        if dataclasses.is_dataclass(hints[f.name]):
            out += _leaf_paths(hints[f.name], f"{prefix}{f.name}.")
        elif instance is not None:
            out.append((prefix + f.name, getattr(instance, f.name)))
    return out


def _hydra_value(value: typing.Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, tuple | list):
        return "[" + ",".join(_hydra_value(v) for v in value) + "]"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{_hydra_value(v)}" for k, v in value.items()) + "}"
    return str(value)


FIELDS = (
    _leaf_paths(ModelConfig, "model.")
    + _leaf_paths(TrainConfig, "train.")
    + _leaf_paths(ChunkSpec, "benchmark.spec.chunk.")
)


@pytest.mark.parametrize("path, value", FIELDS, ids=[p for p, _ in FIELDS])
def test_every_field_takes_its_plain_path(path, value):
    """No `+`: the schema holds every field, and the value reaches the plain config the typed one is built from."""
    cfg = compose([f"{path}={_hydra_value(value)}"])
    got = OmegaConf.select(OmegaConf.create(plain(cfg)), path)
    want = list(value) if isinstance(value, tuple) else value
    assert (OmegaConf.to_container(got) if OmegaConf.is_config(got) else got) == want


def test_plain_overrides_reach_the_typed_configs():
    cfg, spec, model, train = typed(
        [
            "model.variant=iar",
            "model.iar.kv_downsample_ratio=4",
            "train.optim.lr=3e-4",
            "benchmark.spec.chunk.action_horizon=12",
            "model.conditioning.feed_noise=0.1",
        ]
    )
    assert (model.variant, model.iar.kv_downsample_ratio, train.optim.lr) == ("iar", 4, 3e-4)
    assert spec.chunk.action_horizon == model.action_horizon == 12
    assert model.conditioning.feed_noise == 0.1 and model.conditioning.kind == "object_state"
    with pytest.raises(ValueError, match="model.action_horizon=7 contradicts benchmark sim"):
        typed(["model.action_horizon=7"])


@pytest.mark.parametrize(
    "override, hint",
    [
        ("model.variantt=iar", "model.variant"),
        ("model.iar.kv_downsample_ration=4", "model.iar.kv_downsample_ratio"),
        ("train.optim.lrr=1e-4", "train.optim.lr"),
        ("benchmark.spec.chunk.action_horizn=5", "benchmark.spec.chunk.action_horizon"),
    ],
)
def test_a_misspelt_key_fails_with_a_hint(override, hint, capsys):
    assert main(["model-info", override]) == 2
    err = capsys.readouterr().err
    assert "config error" in err and f"Did you mean '{hint}'" in err


def test_model_info_takes_plain_model_overrides(capsys):
    assert main(["model-info", "model=tiny", "model.variant=baseline"]) == 0
    assert '"variant": "baseline"' in capsys.readouterr().out
