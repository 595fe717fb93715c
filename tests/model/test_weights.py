"""Policy directories (safetensors + JSON) and the pi0.5 -> ACoT weight mapping."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from acot.model.config import ConditioningConfig, ModelConfig, model_config_to_dict
from acot.model.policy import ACoTPolicy
from acot.model.weights import FORMAT_VERSION, init_from_pi05, load_policy, save_policy
from tests.model.helpers import make_observation, tiny_config


def test_save_load_round_trip(tmp_path):
    torch.manual_seed(0)
    cfg = tiny_config("ear_iar", state_mode="continuous")
    policy = ACoTPolicy(cfg)
    stats = {"action": {"mean": torch.zeros(4), "std": torch.ones(4)}, "count": 7}
    out = save_policy(tmp_path / "policy", policy, cfg, stats)
    assert sorted(p.name for p in out.iterdir()) == ["config.json", "model.safetensors", "norm_stats.json"]
    assert json.loads((out / "config.json").read_text())["model"] == model_config_to_dict(cfg)

    loaded, loaded_cfg, loaded_stats = load_policy(out)
    assert loaded_cfg == cfg
    assert loaded_stats == {"action": {"mean": [0.0] * 4, "std": [1.0] * 4}, "count": 7}
    for (name, a), (_, b) in zip(policy.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), name
    # freezing survives loading (requires_grad comes from the config, not the file)
    assert [p.requires_grad for p in loaded.parameters()] == [p.requires_grad for p in policy.parameters()]
    obs = make_observation(cfg, batch=2)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    coarse = torch.randn(2, cfg.ref_horizon, cfg.action_dim)
    a = policy.sample_actions(obs, 2, 2, noise=noise, coarse_noise=coarse)["actions"]
    b = loaded.sample_actions(obs, 2, 2, noise=noise, coarse_noise=coarse)["actions"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_object_state_policy_round_trips(tmp_path):
    """The conditioning's weights (keypoint net, head, feeds) and its config survive saving."""
    torch.manual_seed(0)
    conditioning = ConditioningConfig(kind="object_state", env_state_dim=3, feed_noise=0.2, keypoints=4)
    cfg = tiny_config("ear_iar", conditioning=conditioning)
    policy = ACoTPolicy(cfg).eval()
    loaded, loaded_cfg, _ = load_policy(save_policy(tmp_path / "policy", policy, cfg))
    assert loaded_cfg == cfg and loaded_cfg.conditioning == conditioning
    loaded.eval()
    obs = make_observation(cfg, batch=2)
    g = torch.Generator().manual_seed(1)
    noise = torch.randn(2, cfg.action_horizon, cfg.action_dim, generator=g)
    coarse = torch.randn(2, cfg.ref_horizon, cfg.action_dim, generator=g)
    a = policy.sample_actions(obs, 2, 2, noise=noise, coarse_noise=coarse)
    b = loaded.sample_actions(obs, 2, 2, noise=noise, coarse_noise=coarse)
    assert set(a) == set(b) == {"actions", "coarse_actions", "env_state"}
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


@pytest.mark.parametrize("version", [1, None, "2"])
def test_a_policy_of_another_format_version_is_refused_clearly(tmp_path, version):
    """Format 1 (model.aux and the vision keypoint options) is not upgraded: loading it names the version,
    the one this acot writes and what to do, instead of failing on an unknown config key."""
    cfg = tiny_config("baseline")
    out = save_policy(tmp_path / "policy", ACoTPolicy(cfg), cfg)
    meta = json.loads((out / "config.json").read_text())
    assert meta["format_version"] == FORMAT_VERSION == 2
    if version is None:
        del meta["format_version"]
    else:
        meta["format_version"] = version
    (out / "config.json").write_text(json.dumps(meta))
    with pytest.raises(
        ValueError,
        match=rf"(?s)config.json: unsupported format_version {version!r} \(this acot writes 2\).*retrain",
    ):
        load_policy(out)


def test_save_replaces_existing_directory_atomically(tmp_path):
    cfg = tiny_config("baseline")
    save_policy(tmp_path / "p", ACoTPolicy(cfg), cfg, {"v": 1})
    save_policy(tmp_path / "p", ACoTPolicy(cfg), cfg, {"v": 2})
    assert json.loads((tmp_path / "p" / "norm_stats.json").read_text()) == {"v": 2}
    assert [p.name for p in tmp_path.iterdir()] == ["p"]  # no temporary or old directories left


def test_load_missing_directory_says_what_is_missing(tmp_path):
    (tmp_path / "p").mkdir()
    with pytest.raises(FileNotFoundError, match="model.safetensors is missing"):
        load_policy(tmp_path / "p")


# ---------------------------------------------------------------------------------------------------------
# pi0.5: a synthetic checkpoint with LeRobot's exact PI05Policy key layout (written out literally here)
# ---------------------------------------------------------------------------------------------------------


def lerobot_pi05_state(cfg: ModelConfig, prefix: str = "model.") -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(123)
    state: dict[str, torch.Tensor] = {}

    def put(key: str, *shape: int) -> None:
        state[prefix + key] = torch.randn(*shape, generator=g)

    v, w, e = cfg.vision, cfg.llm, cfg.action_expert
    vm = "paligemma_with_expert.paligemma.model.vision_tower.vision_model."
    put(vm + "embeddings.patch_embedding.weight", v.width, 3, v.patch_size, v.patch_size)
    put(vm + "embeddings.patch_embedding.bias", v.width)
    put(vm + "embeddings.position_embedding.weight", cfg.image_tokens, v.width)
    for i in range(v.depth):
        layer = f"{vm}encoder.layers.{i}."
        for proj in ("q_proj", "k_proj", "v_proj", "out_proj"):
            put(f"{layer}self_attn.{proj}.weight", v.width, v.width)
            put(f"{layer}self_attn.{proj}.bias", v.width)
        for norm in ("layer_norm1", "layer_norm2"):
            put(f"{layer}{norm}.weight", v.width)
            put(f"{layer}{norm}.bias", v.width)
        put(f"{layer}mlp.fc1.weight", v.mlp_dim, v.width)
        put(f"{layer}mlp.fc1.bias", v.mlp_dim)
        put(f"{layer}mlp.fc2.weight", v.width, v.mlp_dim)
        put(f"{layer}mlp.fc2.bias", v.width)
    put(vm + "post_layernorm.weight", v.width)
    put(vm + "post_layernorm.bias", v.width)
    put("paligemma_with_expert.paligemma.model.multi_modal_projector.linear.weight", w.width, v.width)
    put("paligemma_with_expert.paligemma.model.multi_modal_projector.linear.bias", w.width)
    lm = "paligemma_with_expert.paligemma.model.language_model."
    put(lm + "embed_tokens.weight", cfg.tokenizer.vocab_size, w.width)
    put("paligemma_with_expert.paligemma.lm_head.weight", cfg.tokenizer.vocab_size, w.width)

    def gemma(root: str, c, adarms: bool) -> None:
        for i in range(c.depth):
            layer = f"{root}layers.{i}."
            put(layer + "self_attn.q_proj.weight", c.num_heads * c.head_dim, c.width)
            put(layer + "self_attn.k_proj.weight", c.num_kv_heads * c.head_dim, c.width)
            put(layer + "self_attn.v_proj.weight", c.num_kv_heads * c.head_dim, c.width)
            put(layer + "self_attn.o_proj.weight", c.width, c.num_heads * c.head_dim)
            put(layer + "mlp.gate_proj.weight", c.mlp_dim, c.width)
            put(layer + "mlp.up_proj.weight", c.mlp_dim, c.width)
            put(layer + "mlp.down_proj.weight", c.width, c.mlp_dim)
            for norm in ("input_layernorm", "post_attention_layernorm"):
                if adarms:
                    put(f"{layer}{norm}.dense.weight", 3 * c.width, c.width)
                    put(f"{layer}{norm}.dense.bias", 3 * c.width)
                else:
                    put(f"{layer}{norm}.weight", c.width)
        if adarms:
            put(root + "norm.dense.weight", 3 * c.width, c.width)
            put(root + "norm.dense.bias", 3 * c.width)
        else:
            put(root + "norm.weight", c.width)

    gemma(lm, w, adarms=False)
    gemma("paligemma_with_expert.gemma_expert.model.", e, adarms=True)
    put("paligemma_with_expert.gemma_expert.lm_head.weight", cfg.tokenizer.vocab_size, e.width)
    put("action_in_proj.weight", e.width, cfg.action_dim)
    put("action_in_proj.bias", e.width)
    put("action_out_proj.weight", cfg.action_dim, e.width)
    put("action_out_proj.bias", cfg.action_dim)
    for mlp in ("time_mlp_in", "time_mlp_out"):
        put(f"{mlp}.weight", e.width, e.width)
        put(f"{mlp}.bias", e.width)
    return state


def test_init_from_pi05_maps_every_weight(tmp_path):
    cfg = tiny_config("ear_iar")
    ckpt = lerobot_pi05_state(cfg)
    save_file(ckpt, str(tmp_path / "model.safetensors"))
    policy = ACoTPolicy(cfg)
    glue_before = {n: p.clone() for n, p in policy.named_parameters() if n.startswith(("iar.", "guidance."))}

    report = init_from_pi05(policy, tmp_path)  # a directory holding model.safetensors
    assert not report.missing and not report.unexpected and not report.mismatched
    assert sorted(report.ignored) == sorted(k for k in ckpt if k.endswith("lm_head.weight"))
    assert set(report.new) == set(glue_before)
    ours = dict(policy.named_parameters())
    assert len(report.loaded) == len(ours) - len(report.new)

    pg = "model.paligemma_with_expert.paligemma.model."
    torch.testing.assert_close(ours["vlm.embedder.weight"], ckpt[pg + "language_model.embed_tokens.weight"])
    torch.testing.assert_close(
        ours["vlm.vision.layers.1.mlp.fc2.bias"],
        ckpt[pg + "vision_tower.vision_model.encoder.layers.1.mlp.fc2.bias"],
    )
    torch.testing.assert_close(
        ours["decoder.experts.llm.layers.2.self_attn.k_proj.weight"],
        ckpt[pg + "language_model.layers.2.self_attn.k_proj.weight"],
    )
    expert_key = (
        "model.paligemma_with_expert.gemma_expert.model.layers.1.post_attention_layernorm.dense.weight"
    )
    for stream in ("ear", "action"):  # the pi0.5 action expert initialises both experts
        torch.testing.assert_close(
            ours[f"decoder.experts.{stream}.layers.1.post_attention_layernorm.dense.weight"], ckpt[expert_key]
        )
    for head in ("action_head", "ear.head"):  # ... and its projections the coarse_* counterparts
        torch.testing.assert_close(ours[f"{head}.in_proj.weight"], ckpt["model.action_in_proj.weight"])
        torch.testing.assert_close(ours[f"{head}.time_mlp_out.bias"], ckpt["model.time_mlp_out.bias"])
    for name, before in glue_before.items():
        torch.testing.assert_close(ours[name], before)


def test_init_from_pi05_without_model_prefix_and_baseline_variant(tmp_path):
    cfg = tiny_config("baseline")
    save_file(lerobot_pi05_state(cfg, prefix=""), str(tmp_path / "ckpt.safetensors"))
    report = init_from_pi05(ACoTPolicy(cfg), tmp_path / "ckpt.safetensors")
    assert not report.missing and not report.unexpected and not report.new


def test_init_from_pi05_is_strict_unless_allowed(tmp_path):
    cfg = tiny_config("ear")
    ckpt = lerobot_pi05_state(cfg)
    dropped = "model.paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight"
    del ckpt[dropped]
    ckpt["model.some_new_head.weight"] = torch.zeros(2)
    save_file(ckpt, str(tmp_path / "m.safetensors"))
    policy = ACoTPolicy(cfg)
    before = policy.vlm.embedder.weight.clone()
    with pytest.raises(ValueError, match="(?s)missing .*unexpected"):
        init_from_pi05(policy, tmp_path / "m.safetensors")
    # each allowance relaxes its own fault only
    with pytest.raises(ValueError, match=r"does not match the model \(unexpected\)"):
        init_from_pi05(policy, tmp_path / "m.safetensors", allow=("missing",))
    with pytest.raises(ValueError, match=r"does not match the model \(missing\)"):
        init_from_pi05(policy, tmp_path / "m.safetensors", allow=["unexpected", "shape_mismatch"])
    assert torch.equal(policy.vlm.embedder.weight, before)  # nothing written when it raises
    report = init_from_pi05(policy, tmp_path / "m.safetensors", allow={"missing", "unexpected"})
    assert report.missing == ["decoder.experts.llm.layers.0.mlp.up_proj.weight"]
    assert report.unexpected == ["model.some_new_head.weight"]
    assert not torch.equal(policy.vlm.embedder.weight, before)


def test_init_from_pi05_errors_name_the_config_option(tmp_path):
    """The refusal says which `model.init_allow` entries would load what matches (and nothing else)."""
    cfg = tiny_config("ear")
    ckpt = lerobot_pi05_state(cfg)
    del ckpt["model.paligemma_with_expert.paligemma.model.language_model.layers.0.mlp.up_proj.weight"]
    ckpt["model.some_new_head.weight"] = torch.zeros(2)
    save_file(ckpt, str(tmp_path / "m.safetensors"))
    with pytest.raises(ValueError, match=r"model\.init_allow=\[missing,unexpected\] loads what matches"):
        init_from_pi05(ACoTPolicy(cfg), tmp_path / "m.safetensors")
    save_file(lerobot_pi05_state(tiny_config("ear", action_dim=7)), str(tmp_path / "wide.safetensors"))
    with pytest.raises(ValueError, match=r"model\.init_allow=\[shape_mismatch\] loads"):
        init_from_pi05(ACoTPolicy(cfg), tmp_path / "wide.safetensors")


def test_init_from_pi05_reports_shape_mismatch(tmp_path):
    cfg = tiny_config("ear")
    save_file(lerobot_pi05_state(tiny_config("ear", action_dim=7)), str(tmp_path / "m.safetensors"))
    policy = ACoTPolicy(cfg)
    with pytest.raises(ValueError, match="action_dim"):
        init_from_pi05(policy, tmp_path / "m.safetensors")
    with pytest.raises(ValueError, match="shape_mismatch"):
        init_from_pi05(policy, tmp_path / "m.safetensors", allow=("missing", "unexpected"))
    before = policy.action_head.in_proj.weight.clone()
    report = init_from_pi05(policy, tmp_path / "m.safetensors", allow=("shape_mismatch",))
    assert {m[0] for m in report.mismatched} == {
        f"{head}.{proj}.{kind}"
        for head in ("action_head", "ear.head")
        for proj, kind in (("in_proj", "weight"), ("out_proj", "weight"), ("out_proj", "bias"))
    }
    assert torch.equal(policy.action_head.in_proj.weight, before)  # a mismatched parameter keeps its init
    summary = report.as_dict()
    json.dumps(summary)  # JSON-ready, as recorded with a run
    assert set(summary) == {"counts", "loaded", "missing", "unexpected", "mismatched", "new", "ignored"}
    assert summary["counts"] == {
        name: len(getattr(report, name))
        for name in ("loaded", "missing", "unexpected", "mismatched", "new", "ignored")
    }
    assert summary["counts"]["mismatched"] == 6 and summary["counts"]["loaded"] == len(report.loaded) > 0
    assert summary["loaded"] == report.loaded


def test_init_from_pi05_missing_file_is_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="pi05"):
        init_from_pi05(ACoTPolicy(tiny_config()), tmp_path / "nope.safetensors")
