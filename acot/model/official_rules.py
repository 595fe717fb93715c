"""The official parameter names -> acot's, as rules: dst [dst_index] = fn(src [src_index]).

One rule per acot tensor (a stacked leaf gives one per layer); `acot.model.official` checks them against a
checkpoint and a model and applies them. Layout changes are in the rules' functions: Linear kernels
[in, out] become weights [out, in]; Einsum heads are flattened head-major; the IAR's learned-query extractors
flatten their pooled heads dim-major (`transpose(0, 2, 1)` before the reshape), so their out_proj rows are
permuted to our head-major order (the same function).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torch import Tensor

from acot.model.config import GemmaConfig, ModelConfig
from acot.model.orbax import Key, OrbaxParams

IMG, LLM = ("PaliGemma", "img"), ("PaliGemma", "llm")
ENC = (*IMG, "Transformer", "encoderblock")
HEADS = {"action_in_proj": "in_proj", "action_out_proj": "out_proj", "time_mlp_in": "time_mlp_in",
          "time_mlp_out": "time_mlp_out"}  # fmt: skip


@dataclass(frozen=True)
class Rule:
    """dst (an acot parameter) [dst_index] = fn(src (an official leaf) [src_index])."""

    src: Key
    dst: str
    fn: Callable[[Tensor], Tensor]
    src_index: int | None = None
    dst_index: int | None = None


# ---------------------------------------------------------------------------------------------------------
# Rules
# ---------------------------------------------------------------------------------------------------------


def _t(x: Tensor) -> Tensor:  # a Linear kernel [in, out] -> weight [out, in]
    return x.transpose(0, 1)


def _same(x: Tensor) -> Tensor:
    return x


def _linear(src: tuple[str, ...], dst: str, **kw) -> list[Rule]:
    return [Rule((*src, "kernel"), f"{dst}.weight", _t, **kw), Rule((*src, "bias"), f"{dst}.bias", _same, **kw)]


def _vision_rules(cfg: ModelConfig) -> list[Rule]:
    v = "vlm.vision"
    rules = [
        Rule((*IMG, "embedding", "kernel"), f"{v}.patch_embedding.weight", lambda x: x.permute(3, 2, 0, 1)),
        Rule((*IMG, "embedding", "bias"), f"{v}.patch_embedding.bias", _same),
        Rule((*IMG, "pos_embedding"), f"{v}.position_embedding.weight", lambda x: x[0]),
        Rule((*IMG, "Transformer", "encoder_norm", "scale"), f"{v}.post_layernorm.weight", _same),
        Rule((*IMG, "Transformer", "encoder_norm", "bias"), f"{v}.post_layernorm.bias", _same),
        *_linear((*IMG, "head"), "vlm.projector"),
    ]
    attn = (*ENC, "MultiHeadDotProductAttention_0")
    for i in range(cfg.vision.depth):
        layer = f"{v}.layers.{i}"
        for norm, ours in (("LayerNorm_0", "layer_norm1"), ("LayerNorm_1", "layer_norm2")):
            rules += [Rule((*ENC, norm, "scale"), f"{layer}.{ours}.weight", _same, src_index=i),
                      Rule((*ENC, norm, "bias"), f"{layer}.{ours}.bias", _same, src_index=i)]  # fmt: skip
        for name, ours in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj")):
            rules += [Rule((*attn, name, "kernel"), f"{layer}.self_attn.{ours}.weight",
                           lambda x: x.flatten(1).transpose(0, 1), src_index=i),  # [w, h, d] -> [h*d, w]
                      Rule((*attn, name, "bias"), f"{layer}.self_attn.{ours}.bias", lambda x: x.flatten(),
                           src_index=i)]  # fmt: skip
        rules += [
            Rule((*attn, "out", "kernel"), f"{layer}.self_attn.out_proj.weight",
                 lambda x: x.flatten(0, 1).transpose(0, 1), src_index=i),  # [h, d, w] -> [w, h*d]
            Rule((*attn, "out", "bias"), f"{layer}.self_attn.out_proj.bias", _same, src_index=i),
            *_linear((*ENC, "MlpBlock_0", "Dense_0"), f"{layer}.mlp.fc1", src_index=i),
            *_linear((*ENC, "MlpBlock_0", "Dense_1"), f"{layer}.mlp.fc2", src_index=i),
        ]  # fmt: skip
    return rules


def _heads(x: Tensor) -> Tensor:  # an Einsum's [n, w, d] -> a Linear weight [n * d, w], head-major
    return x.transpose(1, 2).flatten(0, 1)


def _norm_rules(src: Key, dst: str, adaptive: bool, index: int | None) -> list[Rule]:
    if not adaptive:
        return [Rule((*src, "scale"), f"{dst}.weight", _same, src_index=index)]
    return _linear((*src, "Dense_0"), f"{dst}.dense", src_index=index)


def _expert_rules(cfg: GemmaConfig, suffix: str, expert: str, adaptive: bool, fused_qkv: bool) -> list[Rule]:
    layers = (*LLM, "layers")
    stack = f"decoder.experts.{expert}"
    rules = _norm_rules((*LLM, f"final_norm{suffix}"), f"{stack}.norm", adaptive, None)
    for i in range(cfg.depth):
        layer = f"{stack}.layers.{i}"
        if fused_qkv:
            qkv = (*layers, "attn", f"qkv_einsum{suffix}", "w")
            rules += [Rule(qkv, f"{layer}.self_attn.{p}_proj.weight", lambda x, j=j: _heads(x[j]), src_index=i)
                      for j, p in enumerate("qkv")]  # fmt: skip
        else:
            kv = (*layers, "attn", f"kv_einsum{suffix}", "w")
            rules += [
                Rule((*layers, "attn", f"q_einsum{suffix}", "w"), f"{layer}.self_attn.q_proj.weight", _heads,
                     src_index=i),
                Rule(kv, f"{layer}.self_attn.k_proj.weight", lambda x: _heads(x[0]), src_index=i),
                Rule(kv, f"{layer}.self_attn.v_proj.weight", lambda x: _heads(x[1]), src_index=i),
            ]  # fmt: skip
        gating = (*layers, f"mlp{suffix}", "gating_einsum")
        rules += [
            Rule((*layers, "attn", f"attn_vec_einsum{suffix}", "w"), f"{layer}.self_attn.o_proj.weight",
                 lambda x: x.flatten(0, 1).transpose(0, 1), src_index=i),  # [n, d, w] -> [w, n*d]
            Rule(gating, f"{layer}.mlp.gate_proj.weight", lambda x: _t(x[0]), src_index=i),
            Rule(gating, f"{layer}.mlp.up_proj.weight", lambda x: _t(x[1]), src_index=i),
            Rule((*layers, f"mlp{suffix}", "linear"), f"{layer}.mlp.down_proj.weight", _t, src_index=i),
            *_norm_rules((*layers, f"pre_attention_norm{suffix}"), f"{layer}.input_layernorm", adaptive, i),
            *_norm_rules((*layers, f"pre_ffw_norm{suffix}"), f"{layer}.post_attention_layernorm", adaptive, i),
        ]  # fmt: skip
    return rules


def _head_rules(prefix: str, dst: str) -> list[Rule]:
    return [r for name, ours in HEADS.items() for r in _linear((prefix + name,), f"{dst}.{ours}")]


def _attention_rules(src: str, dst: str, hidden: int) -> list[Rule]:
    """UnifiedAttentionModule (q_proj, kv_proj, nnx.MultiHeadAttention, fc_out) -> GuidanceAttention."""
    rules = [*_linear((src, "q_proj"), f"{dst}.q_proj"), *_linear((src, "fc_out"), f"{dst}.fc_out")]
    for j, ours in enumerate(("k_proj", "v_proj")):  # kv_proj's output is [K | V]
        part = slice(j * hidden, (j + 1) * hidden)
        rules += [Rule((src, "kv_proj", "kernel"), f"{dst}.{ours}.weight", lambda x, p=part: _t(x[:, p])),
                  Rule((src, "kv_proj", "bias"), f"{dst}.{ours}.bias", lambda x, p=part: x[p])]  # fmt: skip
    for name, ours in (("query", "attn_q"), ("key", "attn_k"), ("value", "attn_v")):
        rules += [Rule((src, "attn", name, "kernel"), f"{dst}.{ours}.weight", lambda x: _t(x.flatten(1))),
                  Rule((src, "attn", name, "bias"), f"{dst}.{ours}.bias", lambda x: x.flatten())]  # fmt: skip
    return rules + [
        Rule((src, "attn", "out", "kernel"), f"{dst}.attn_out.weight", lambda x: _t(x.flatten(0, 1))),
        Rule((src, "attn", "out", "bias"), f"{dst}.attn_out.bias", _same),
    ]


def _guidance_rules(cfg: ModelConfig) -> list[Rule]:
    w = cfg.action_expert.width
    if cfg.variant == "baseline":
        return []
    if cfg.variant == "ear_iar":
        return [
            *_attention_rules("explicit_action_reasoner", "guidance.explicit_attn", w),
            *_attention_rules("implicit_action_reasoner_interact", "guidance.implicit_attn", w),
            *_linear(("explicit_action_reason_proj",), "guidance.explicit_proj"),
            *_linear(("implicit_action_reason_proj",), "guidance.implicit_proj"),
            *_attention_rules("action_reasoning_fusion", "guidance.fusion", w),
        ]
    source = "explicit_action_reasoner" if cfg.variant == "ear" else "implicit_action_reasoner_interact"
    fusion = [r for j in range(3) for r in _linear(("action_reasoning_fusion", f"fc{j + 1}"), f"guidance.fusion.{j}")]
    return [*_attention_rules(source, "guidance.attn", w), *fusion]


def _iar_rules(cfg: ModelConfig) -> list[Rule]:
    iar, src, dst = cfg.iar, "implicit_action_reasoner", "iar.extractor"
    rules = []
    if iar.extractor != "attention_pooling":
        rules += [Rule((src, "query_params", str(layer)), f"{dst}.query.queries", _same, dst_index=layer)
                  for layer in range(cfg.llm.depth)]  # fmt: skip
    width = cfg.llm.head_dim // iar.kv_downsample_ratio if iar.extractor == "downsample" else (
        iar.num_heads * cfg.llm.head_dim)  # fmt: skip
    heads = iar.num_heads

    def head_major(x: Tensor) -> Tensor:  # official rows d * heads + h -> ours h * (width / heads) + d
        return x.unflatten(0, (width // heads, heads)).transpose(0, 1).flatten(0, 1)

    out = _same if iar.extractor == "attention_pooling" else head_major
    for g in range(cfg.llm.depth // iar.projector_group_size):
        for name in ("q_proj", "k_proj", "v_proj"):
            rules += [Rule((src, name, str(g), "kernel"), f"{dst}.{name}.weight", _same, dst_index=g),
                      Rule((src, name, str(g), "bias"), f"{dst}.{name}.bias", _same, dst_index=g)]  # fmt: skip
        rules += [Rule((src, "out_proj", str(g), "kernel"), f"{dst}.out_proj.weight", out, dst_index=g),
                  Rule((src, "out_proj", str(g), "bias"), f"{dst}.out_proj.bias", _same, dst_index=g)]  # fmt: skip
    return rules


def acot_rules(cfg: ModelConfig, fused_qkv: bool = False) -> list[Rule]:
    """Every tensor of an ACoT-VLA checkpoint of this shape."""
    rules = [*_vision_rules(cfg), Rule((*LLM, "embedder", "input_embedding"), "vlm.embedder.weight", _same)]
    rules += _expert_rules(cfg.llm, "", "llm", adaptive=False, fused_qkv=fused_qkv)
    rules += _expert_rules(cfg.action_expert, "_2", "action", adaptive=True, fused_qkv=fused_qkv)
    rules += _head_rules("", "action_head")
    if cfg.uses_ear:
        rules += _expert_rules(cfg.ear_expert, "_1", "ear", adaptive=True, fused_qkv=fused_qkv)
        rules += _head_rules("coarse_", "ear.head")
    if cfg.uses_iar:
        rules += _iar_rules(cfg)
    return rules + _guidance_rules(cfg)


def pi05_rules(cfg: ModelConfig, adaptive: bool, fused_qkv: bool = False) -> list[Rule]:
    """A pi0 / pi0.5 checkpoint ([PaliGemma, action expert]) into an ACoT model: its action expert and heads
    initialise both of ours, as the official ACoT loader clones them."""
    rules = [*_vision_rules(cfg), Rule((*LLM, "embedder", "input_embedding"), "vlm.embedder.weight", _same)]
    rules += _expert_rules(cfg.llm, "", "llm", adaptive=False, fused_qkv=fused_qkv)
    experts = [("action", "action_head")] + ([("ear", "ear.head")] if cfg.uses_ear else [])
    for expert, head in experts:
        rules += _expert_rules(cfg.action_expert, "_1", expert, adaptive=adaptive, fused_qkv=fused_qkv)
        rules += _head_rules("", head)
    return rules


def unused_official(params: OrbaxParams, cfg: ModelConfig) -> list[Key]:
    """Official leaves a variant without the EAR holds but never reads (the coarse expert and heads)."""
    if cfg.uses_ear:
        return []
    coarse = {f"{n}_1" for n in ("q_einsum", "kv_einsum", "qkv_einsum", "attn_vec_einsum", "mlp",
                                 "pre_attention_norm", "pre_ffw_norm", "final_norm")}  # fmt: skip
    return [k for k in params if k[0].startswith("coarse_") or (k[:2] == LLM and coarse & set(k))]
