"""The official JAX parameter tree (openpi / ACoT-VLA) -> acot's state dict, one tensor at a time.

Official names (a scanned stack has a leading layer axis; expert i > 0 carries the suffix `_i`):

    PaliGemma/img/embedding, pos_embedding, Transformer/encoderblock/*, encoder_norm, head  -> vlm.vision.*, vlm.projector
    PaliGemma/llm/embedder/input_embedding                                                 -> vlm.embedder
    PaliGemma/llm/layers/{attn/{q,kv,attn_vec}_einsum, mlp, pre_attention_norm, pre_ffw_norm}{_i}
                                                            -> decoder.experts.<expert>.layers.<l>.*
    PaliGemma/llm/final_norm{_i}                            -> decoder.experts.<expert>.norm
    action_{in,out}_proj, time_mlp_{in,out}                 -> action_head.*
    coarse_action_{in,out}_proj, coarse_time_mlp_{in,out}   -> ear.head.*             (ACoT-VLA)
    implicit_action_reasoner/{query_params,q,k,v,out_proj}  -> iar.extractor.*       (ACoT-VLA)
    explicit_action_reasoner, implicit_action_reasoner_interact, *_reason_proj, action_reasoning_fusion
                                                            -> guidance.*             (ACoT-VLA)

ACoT-VLA's experts are [PaliGemma, coarse (EAR), action]; pi0 / pi0.5 have [PaliGemma, action], whose action
expert and heads initialise both of ours, as the official ACoT loader does (training/weight_loaders.py).
An ACoT-VLA built without the EAR still holds the coarse expert and heads, unused: they are reported, not
loaded. The name and layout rules are in official_rules.py; this module reads a checkpoint's shapes into a
ModelConfig, checks the rules against checkpoint and model, and copies tensor by tensor.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor, nn

from acot.model.config import (
    AGPConfig,
    FlowConfig,
    GemmaConfig,
    IARConfig,
    ModelConfig,
    TokenizerConfig,
    VisionConfig,
)
from acot.model.official_rules import ENC, IMG, LLM, Rule, acot_rules, pi05_rules, unused_official
from acot.model.orbax import Key, OrbaxParams

# The camera names the official model expects, in its order (openpi models/model.py IMAGE_KEYS)
OFFICIAL_IMAGE_KEYS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
ALLOWANCES = ("missing", "shape_mismatch", "unexpected")


@dataclass
class ImportReport:
    kind: str  # "acot" (every tensor of an ACoT-VLA checkpoint) or "pi05" (pi0 / pi0.5 initialisation)
    loaded: list[str] = field(default_factory=list)  # our parameters filled
    missing: list[str] = field(default_factory=list)  # ours, absent from the checkpoint
    unexpected: list[str] = field(default_factory=list)  # checkpoint leaves no rule reads
    mismatched: list[tuple[str, tuple[int, ...], tuple[int, ...]]] = field(default_factory=list)
    unused: list[str] = field(default_factory=list)  # official leaves this variant never reads
    new: list[str] = field(default_factory=list)  # ours that pi0 / pi0.5 cannot have (glue keeps its init)
    counts: dict[str, int] = field(default_factory=dict)  # parameters (elements) per group, both sides

    def as_dict(self) -> dict[str, Any]:
        lists = {k: v for k, v in self.__dict__.items() if isinstance(v, list)}
        return {"kind": self.kind, "counts": {k: len(v) for k, v in lists.items()}, **lists,
                "elements": self.counts}  # fmt: skip

    def summary(self, limit: int = 8) -> str:
        def head(items: list) -> str:
            more = f" ... (+{len(items) - limit})" if len(items) > limit else ""
            return ", ".join(str(i) for i in items[:limit]) + more

        lines = [f"mapped {len(self.loaded)} parameters, unused official {len(self.unused)}, new {len(self.new)}"]
        lines += [f"{n} ({len(getattr(self, n))}): {head(getattr(self, n))}"
                  for n in ("missing", "unexpected", "mismatched") if getattr(self, n)]  # fmt: skip
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------
# Shapes: a ModelConfig that expresses the checkpoint
# ---------------------------------------------------------------------------------------------------------


def _gemma(params: OrbaxParams, suffix: str) -> GemmaConfig | None:
    attn = (*LLM, "layers", "attn")
    if (*attn, f"q_einsum{suffix}", "w") in params:
        depth, heads, width, head_dim = params.shape((*attn, f"q_einsum{suffix}", "w"))
        kv_heads = params.shape((*attn, f"kv_einsum{suffix}", "w"))[2]
    elif (*attn, f"qkv_einsum{suffix}", "w") in params:
        depth, _, heads, width, head_dim = params.shape((*attn, f"qkv_einsum{suffix}", "w"))
        kv_heads = heads
    else:
        return None
    mlp_dim = params.shape((*LLM, "layers", f"mlp{suffix}", "gating_einsum"))[-1]
    return GemmaConfig(width, depth, mlp_dim, heads, kv_heads, head_dim)


def vision_config(params: OrbaxParams) -> tuple[VisionConfig, int]:
    """SigLIP's shape and the image size its position embedding was built for."""
    patch, _, _, width = params.shape((*IMG, "embedding", "kernel"))
    depth, _, mlp_dim = params.shape((*ENC, "MlpBlock_0", "Dense_0", "kernel"))
    heads = params.shape((*ENC, "MultiHeadDotProductAttention_0", "query", "kernel"))[2]
    tokens = params.shape((*IMG, "pos_embedding"))[1]
    side = round(tokens**0.5)
    if side * side != tokens:
        raise ValueError(f"SigLIP pos_embedding has {tokens} tokens, not a square grid")
    return VisionConfig(patch, width, depth, mlp_dim, heads), side * patch


def _iar(params: OrbaxParams, llm: GemmaConfig, mask_padding: bool) -> IARConfig:
    root = ("implicit_action_reasoner",)
    groups = sum(1 for k in params if k[:2] == (*root, "k_proj") and k[-1] == "kernel")
    width = params.shape((*root, "q_proj", "0", "kernel"))[1]
    common = {"projector_group_size": llm.depth // groups, "num_heads": llm.num_heads,
              "mask_padding": mask_padding}  # fmt: skip
    if (*root, "query_params", "0") not in params:
        return IARConfig(extractor="attention_pooling", **common)
    queries = params.shape((*root, "query_params", "0"))[0]
    if width == llm.num_heads * llm.head_dim:
        return IARConfig(extractor="learnable_queries", num_queries=queries, **common)
    if llm.head_dim % width:
        raise ValueError(f"IAR width {width} does not divide head_dim {llm.head_dim}")
    return IARConfig(extractor="downsample", kv_downsample_ratio=llm.head_dim // width, num_queries=queries,
                     **common)  # fmt: skip


def official_config(
    params: OrbaxParams,
    *,
    action_horizon: int = ModelConfig.action_horizon,
    ref_horizon: int = ModelConfig.ref_horizon,
    max_token_len: int = 200,
    image_keys: tuple[str, ...] = OFFICIAL_IMAGE_KEYS,
    tokenizer_path: str | None = None,
    official_behaviour: bool = True,
) -> ModelConfig:
    """The ModelConfig of an ACoT-VLA (pi0.5-style) checkpoint. Horizons, prompt length and camera names are
    not in the parameters: they come from the checkpoint's training config. `official_behaviour` turns on
    the switches that restore the official computation where acot deviates (docs/model.md)."""
    llm, ear, action = _gemma(params, ""), _gemma(params, "_1"), _gemma(params, "_2")
    if llm is None or ear is None or action is None:
        raise ValueError(
            f"{params.path} is not an ACoT-VLA checkpoint (it needs three experts: PaliGemma, coarse and action); "
            "a pi0 / pi0.5 checkpoint initialises a model instead (model.init)."
        )
    if ("state_proj", "kernel") in params:
        raise ValueError(f"{params.path} is a pi0-style ACoT-VLA (pi05=False), which acot does not implement.")
    vision, image_size = vision_config(params)
    uses_ear = ("explicit_action_reasoner", "q_proj", "kernel") in params
    uses_iar = ("implicit_action_reasoner", "q_proj", "0", "kernel") in params
    variant = {(False, False): "baseline", (True, False): "ear", (False, True): "iar", (True, True): "ear_iar"}
    agp = ("explicit_action_reasoner" if uses_ear else "implicit_action_reasoner_interact", "attn", "query",
           "kernel")  # fmt: skip
    return ModelConfig(
        variant=variant[uses_ear, uses_iar],
        action_dim=params.shape(("action_in_proj", "kernel"))[0],
        action_horizon=action_horizon,
        ref_horizon=ref_horizon,
        state_dim=params.shape(("action_in_proj", "kernel"))[0],  # pi0.5 pads the state to the action width
        state_mode="discrete",  # pi0.5 writes the state into the prompt
        image_keys=tuple(image_keys),
        image_size=image_size,
        max_token_len=max_token_len,
        tokenizer=TokenizerConfig(path=tokenizer_path, vocab_size=params.shape((*LLM, "embedder", "input_embedding"))[0]),
        vision=vision,
        llm=llm,
        ear_expert=ear,
        action_expert=action,
        iar=_iar(params, llm, mask_padding=not official_behaviour) if uses_iar else IARConfig(),
        agp=AGPConfig(num_heads=params.shape(agp)[1] if uses_ear or uses_iar else 4),
        flow=FlowConfig(mask_padded_steps=not official_behaviour,
                        time_precision="float32" if official_behaviour else "float64"),
    )


# ---------------------------------------------------------------------------------------------------------
# Applying them
# ---------------------------------------------------------------------------------------------------------


def _src_shape(params: OrbaxParams, rule: Rule) -> tuple[int, ...]:
    shape = params.shape(rule.src)
    return shape[1:] if rule.src_index is not None else shape


def _dst_shape(ours: dict[str, Tensor], rule: Rule) -> tuple[int, ...]:
    shape = tuple(ours[rule.dst].shape)
    return shape[1:] if rule.dst_index is not None else shape


@torch.no_grad()
def load_official(
    model: nn.Module,
    params: OrbaxParams,
    rules: list[Rule],
    kind: str,
    allow: Collection[str] = (),
    ignore: Collection[Key] = (),
    new_prefixes: tuple[str, ...] = (),
    check_only: bool = False,
) -> ImportReport:
    """Check every rule against the checkpoint's metadata and the model's shapes, then copy tensor by tensor
    (a stacked leaf one layer at a time). Raises, writing nothing, on missing / unexpected / mis-shaped
    tensors unless `allow` names the kind of gap."""
    bad = [a for a in allow if a not in ALLOWANCES]
    if bad:
        raise ValueError(f"allow={sorted(allow)}: {bad} not in {ALLOWANCES}.")
    ours = dict(model.named_parameters())
    report = ImportReport(kind=kind, unused=["/".join(k) for k in ignore])
    report.new = [n for n in ours if n.startswith(new_prefixes)] if new_prefixes else []
    layers: dict[Key, int] = {}  # a stacked leaf's layer count, as the rules read it
    for rule in rules:
        if rule.src_index is not None:
            layers[rule.src] = max(layers.get(rule.src, 0), rule.src_index + 1)
    plan, read = [], set(ignore)
    for rule in rules:
        if rule.src not in params:
            continue
        read.add(rule.src)
        if rule.dst not in ours:
            report.unexpected.append(f"{'/'.join(rule.src)} -> {rule.dst}")
            continue
        want = _dst_shape(ours, rule)
        got = tuple(rule.fn(torch.empty(_src_shape(params, rule), device="meta")).shape)
        if rule.src_index is not None and params.shape(rule.src)[0] != layers[rule.src]:  # another depth
            report.mismatched.append((rule.dst, params.shape(rule.src), (layers[rule.src], *want)))
        elif got != want:
            report.mismatched.append((rule.dst, got, want))
        else:
            plan.append(rule)
    report.unexpected += ["/".join(k) for k in params if k not in read]
    filled = {r.dst for r in plan} | {m[0] for m in report.mismatched}
    report.missing = [n for n in ours if n not in filled and n not in report.new]
    report.loaded = sorted({r.dst for r in plan})
    report.counts = {"official": sum(_numel(params.shape(k)) for k in params),
                     "acot": sum(p.numel() for p in ours.values()),
                     "unused_official": sum(_numel(params.shape(k)) for k in ignore)}  # fmt: skip
    faults = {"missing": report.missing, "unexpected": report.unexpected, "shape_mismatch": report.mismatched}
    refused = [name for name, items in faults.items() if items and name not in allow]
    if refused:
        raise ValueError(
            f"checkpoint {params.path} does not match the model ({', '.join(refused)}):\n{report.summary()}\n"
            f"Match the model's shapes to the checkpoint, or allow the gap explicitly: allow=[{','.join(refused)}]."
        )
    if not check_only:
        for rule, tensor in _tensors(params, plan):
            target = ours[rule.dst] if rule.dst_index is None else ours[rule.dst][rule.dst_index]
            target.copy_(tensor.to(target.dtype))
    return report


def _tensors(params: OrbaxParams, plan: list[Rule]) -> Iterator[tuple[Rule, Tensor]]:
    """Each leaf (or layer slice) read once, for all the rules that read it."""
    by_source: dict[tuple[Key, int | None], list[Rule]] = {}
    for rule in plan:
        by_source.setdefault((rule.src, rule.src_index), []).append(rule)
    for (src, index), group in by_source.items():
        tensor = params.read(src, index)
        for rule in group:
            yield rule, rule.fn(tensor)


def _numel(shape: tuple[int, ...]) -> int:
    n = 1
    for s in shape:
        n *= s
    return n


def import_acot(
    path: str, *, allow: Collection[str] = (), dtype: torch.dtype = torch.float32, **shapes: Any
) -> tuple[nn.Module, ModelConfig, ImportReport]:
    """An ACoT-VLA orbax checkpoint -> (ACoTPolicy with every tensor mapped, its ModelConfig, the report).
    `shapes`: official_config's keywords (horizons, prompt length, cameras, tokenizer path)."""
    from acot.model.policy import ACoTPolicy

    params = OrbaxParams(path)
    cfg = official_config(params, **shapes)
    fused = (*LLM, "layers", "attn", "qkv_einsum", "w") in params
    model = ACoTPolicy(cfg).to(dtype)
    report = load_official(model, params, acot_rules(cfg, fused), "acot", allow, unused_official(params, cfg))
    return model, cfg, report


def init_from_openpi(
    model: nn.Module, path: str, allow: Collection[str] = (), check_only: bool = False
) -> ImportReport:
    """`model.init` from an openpi pi0 / pi0.5 orbax checkpoint (openpi's own JAX format): the VLM, and the
    action expert and heads into both of ours; the ACoT glue keeps its init (weights.NEW_PREFIXES)."""
    from acot.model.weights import NEW_PREFIXES

    params = OrbaxParams(path)
    if (*LLM, "layers", "attn", "q_einsum_2", "w") in params:
        raise ValueError(
            f"{params.path} is an ACoT-VLA checkpoint (three experts), not pi0 / pi0.5: convert it whole with "
            "`acot import-checkpoint` and train from that policy instead of model.init."
        )
    fused = (*LLM, "layers", "attn", "qkv_einsum", "w") in params
    adaptive = (*LLM, "layers", "pre_attention_norm_1", "Dense_0", "kernel") in params  # pi0.5: adaRMS
    rules = pi05_rules(model.cfg, adaptive=adaptive, fused_qkv=fused)
    return load_official(model, params, rules, "pi05", allow, new_prefixes=NEW_PREFIXES, check_only=check_only)


@torch.no_grad()
def official_glue_init(model: nn.Module, std: float = 0.02, seed: int = 0) -> list[str]:
    """The official loader's init of the parameters pi0.5 lacks (training/weight_loaders.py `_merge_params`):
    each official leaf gets N(0, std) drawn from the same fixed key, so leaves of one shape start identical,
    biases included. Drawn here per official leaf shape from a torch generator seeded alike (JAX's values
    themselves need JAX's PRNG), then laid out as ours: a grouped projector or per-layer query is one leaf per
    group or layer officially, a GuidanceAttention's k/v one `kv_proj` leaf. -> the parameters set."""
    from acot.model.agp import GuidanceAttention
    from acot.model.iar import GroupedLinear, LearnedQueries

    def draw(*shape: int) -> Tensor:
        return torch.randn(shape, generator=torch.Generator().manual_seed(seed)) * std

    done: list[str] = []
    inside: set[int] = set()  # the Linears of a GuidanceAttention, initialised with it
    for root in ("iar", "guidance"):
        for name, module in (getattr(model, root, None) or nn.Module()).named_modules(prefix=root):
            if id(module) in inside:
                continue
            if isinstance(module, GroupedLinear):
                groups, i, o = module.weight.shape
                module.weight.copy_(draw(i, o).expand(groups, i, o))
                module.bias.copy_(draw(o).expand(groups, o))
            elif isinstance(module, LearnedQueries):
                depth, q, d = module.queries.shape
                module.queries.copy_(draw(q, d).expand(depth, q, d))
            elif isinstance(module, GuidanceAttention):
                _guidance_attention_init(module, draw)
                inside.update(id(m) for m in module.modules())
            elif isinstance(module, nn.Linear):
                module.weight.copy_(draw(module.in_features, module.out_features).T)
                module.bias.copy_(draw(module.out_features))
            else:
                continue
            done.append(name)
    return done


def _guidance_attention_init(m, draw) -> None:
    """UnifiedAttentionModule's leaves: q_proj and fc_out kernels [in, out]; kv_proj [in, 2h] split into our
    k / v; nnx.MultiHeadAttention's query / key / value kernels [h, heads, h / heads], out [heads, h / heads, h]."""
    hidden, heads = m.q_proj.out_features, m.num_heads
    for linear in (m.q_proj, m.fc_out):
        linear.weight.copy_(draw(linear.in_features, linear.out_features).T)
        linear.bias.copy_(draw(linear.out_features))
    kv, kv_bias = draw(m.k_proj.in_features, 2 * hidden), draw(2 * hidden)
    for j, linear in enumerate((m.k_proj, m.v_proj)):
        linear.weight.copy_(kv[:, j * hidden : (j + 1) * hidden].T)
        linear.bias.copy_(kv_bias[j * hidden : (j + 1) * hidden])
    for linear in (m.attn_q, m.attn_k, m.attn_v):
        linear.weight.copy_(draw(hidden, heads, hidden // heads).flatten(1).T)
        linear.bias.copy_(draw(heads, hidden // heads).flatten())
    m.attn_out.weight.copy_(draw(heads, hidden // heads, hidden).flatten(0, 1).T)
    m.attn_out.bias.copy_(draw(hidden))


def with_official_behaviour(cfg: ModelConfig) -> ModelConfig:
    """The same model with every deviation switch set to the official computation."""
    flow = replace(cfg.flow, mask_padded_steps=False, time_precision="float32")
    return replace(cfg, iar=replace(cfg.iar, mask_padding=False), flow=flow)
