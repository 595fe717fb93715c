"""Typed configuration of the ACoT-VLA model.

Every knob of the model lives in one frozen dataclass tree rooted at `ModelConfig`. Defaults are the
official full-size shapes (PaliGemma 3B + two Gemma-300M experts); `presets.py` derives `tiny` / `small`.
`model_config_from_dict` is the one entry from plain dicts (a Hydra `model` node): it starts from a preset
and applies nested overrides, so `configs/model/<preset>.yaml` only says what differs.
"""

from __future__ import annotations

import dataclasses
import difflib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

VARIANTS = ("baseline", "ear", "iar", "ear_iar")
STATE_MODES = ("none", "discrete", "continuous")
VISION_STEMS = ("patch", "conv")
KEYPOINT_READOUTS = ("tokens", "summary")
KEYPOINT_HEATS = ("standardized", "raw")
EXTRACTORS = ("downsample", "learnable_queries", "attention_pooling")
TOKENIZERS = ("bytes", "words", "sentencepiece")
FROZEN_DTYPES = ("bfloat16", "float32")
AUX_KINDS = ("none", "env_state", "env_state_token", "env_state_guide")
FEED_SOURCES = ("estimate", "truth")

# ids 0..2 are pad / bos / eos, then one id per UTF-8 byte (see tokenizer.ByteTokenizer).
BYTE_VOCAB_SIZE = 3 + 256
# ids 0..2 as above, then 4096 hash buckets of lower-cased words and punctuation (tokenizer.WordHashTokenizer).
WORD_VOCAB_SIZE = 3 + 4096
_MIN_WORD_VOCAB_SIZE = 3 + 256  # fewer buckets and distinct words of one instruction set start to collide


def _check_choice(name: str, value: str, options: Sequence[str]) -> None:
    if value in options:
        return
    close = difflib.get_close_matches(str(value), options, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"{name}={value!r} is not one of {tuple(options)}.{hint}")


def _check_positive(owner: str, **values: int) -> None:
    for name, value in values.items():
        if not isinstance(value, int) or value < 1:
            raise ValueError(f"{owner}.{name} must be a positive integer, got {value!r}.")


@dataclass(frozen=True)
class GemmaConfig:
    """One Gemma-style decoder stack (the VLM's LLM or an action expert)."""

    width: int = 2048
    depth: int = 18
    mlp_dim: int = 16_384
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256

    def __post_init__(self) -> None:
        _check_positive(
            "GemmaConfig",
            width=self.width,
            depth=self.depth,
            mlp_dim=self.mlp_dim,
            num_heads=self.num_heads,
            num_kv_heads=self.num_kv_heads,
            head_dim=self.head_dim,
        )
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"GemmaConfig.num_heads={self.num_heads} must be a multiple of num_kv_heads="
                f"{self.num_kv_heads} (grouped-query attention shares each K/V head among query heads)."
            )
        if self.head_dim % 2:
            raise ValueError(f"GemmaConfig.head_dim={self.head_dim} must be even for rotary embeddings.")


GEMMA_2B = GemmaConfig()
GEMMA_300M = GemmaConfig(width=1024, mlp_dim=4096)


@dataclass(frozen=True)
class VisionConfig:
    """SigLIP ViT; its output is projected to the LLM width. Default: So400m/14."""

    patch_size: int = 14
    width: int = 1152
    depth: int = 27
    mlp_dim: int = 4304
    num_heads: int = 16
    # patch: SigLIP's one strided convolution (the layout PaliGemma weights load into); conv: 3x3 stride-2
    # convolutions down to the same token grid (Xiao et al. 2021, "Early convolutions help transformers see
    # better"), for towers trained from scratch on little data, where a patch stem learns slowly.
    stem: str = "patch"
    # Channels of the conv stem's first layer, doubled per layer up to `width`. Its first two layers run at
    # 32x32 and 16x16 for 64 px images, so they set most of its cost (16: ~2.5x cheaper than 32 on CPU).
    stem_channels: int = 32
    # Spatial-softmax keypoint tokens appended to each camera's grid (0: none, as in SigLIP): a small
    # full-resolution conv net's heatmaps reduced to expected image coordinates (Levine et al. 2016), so a
    # tower trained from scratch gets object positions at sub-patch precision from the first steps.
    keypoints: int = 0
    # Width of the keypoint conv net. Its two 3x3 layers run at half resolution, so their cost grows with its
    # square: forward + backward for 32 images of 64 px on one busy core, ~25 ms at 16, ~65-85 ms at 32.
    keypoint_channels: int = 32
    # How the keypoints enter the tower (acot/model/siglip.py): `tokens`, one per keypoint (K per camera);
    # `summary`, one token per camera embedding all 2K coordinates.
    keypoint_readout: str = "tokens"
    # What the spatial softmax of each keypoint sees (acot/model/siglip.py): `raw`, the maps as the net gives
    # them (Levine et al.), nearly flat over 32x32 positions at initialisation and, in 3 of 4 `sim` seeds,
    # to the end; `standardized`, each map shifted and scaled to zero mean and unit variance over its pixels,
    # so softmax(temperature * map) starts peaked whatever the net's scale. Over three `sim` seeds the two
    # scored the same mean (README, "Keypoints that never moved"), so `raw` is the library default; `sim`'s
    # recipe uses `standardized` with aux.kind=env_state_guide (configs/benchmark/sim.yaml).
    keypoint_heat: str = "raw"
    # The softmax temperature at initialisation (learned after): 1 for raw maps; 2 on standardized ones gives
    # entropy ~log(n) - 2, the sharpness the best raw seed reached by itself.
    keypoint_temperature: float = 1.0
    # Also add every camera's keypoint coordinates to the action and EAR streams' tokens and adaRMS conditions
    # (acot/model/feed.py), the observation conditioning of diffusion_policy's denoiser: the positions reach the
    # suffix without an attention read over the prefix. Trained end to end by the flow losses. Off by default
    # (the official model); `sim`'s recipe turns it on (README, "The keypoints as an input").
    keypoint_feed: bool = False

    def __post_init__(self) -> None:
        _check_choice("vision.stem", self.stem, VISION_STEMS)
        if not isinstance(self.keypoint_feed, bool):
            raise ValueError(f"vision.keypoint_feed must be true or false, got {self.keypoint_feed!r}")
        if self.keypoint_feed and self.keypoints < 1:
            raise ValueError(
                "vision.keypoint_feed=true feeds the keypoints' coordinates to the suffix, so it needs keypoints: "
                "set vision.keypoints (e.g. 16) or vision.keypoint_feed=false"
            )
        _check_choice("vision.keypoint_readout", self.keypoint_readout, KEYPOINT_READOUTS)
        _check_choice("vision.keypoint_heat", self.keypoint_heat, KEYPOINT_HEATS)
        if not self.keypoint_temperature > 0:
            raise ValueError(
                f"vision.keypoint_temperature={self.keypoint_temperature}: the initial softmax temperature "
                "must be > 0 (2.0 for standardized heatmaps, 1.0 for raw ones)"
            )
        if self.keypoints < 0:
            raise ValueError(
                f"vision.keypoints={self.keypoints}: use 0 (no keypoint tokens) or a count such as 16"
            )
        if self.stem == "conv" and (self.patch_size < 2 or self.patch_size & (self.patch_size - 1)):
            raise ValueError(
                f"vision.stem=conv halves the resolution per layer, so vision.patch_size must be a power of 2 "
                f"(got {self.patch_size}); use 8 or 16, or stem=patch"
            )
        _check_positive(
            "VisionConfig",
            patch_size=self.patch_size,
            width=self.width,
            depth=self.depth,
            mlp_dim=self.mlp_dim,
            num_heads=self.num_heads,
            stem_channels=self.stem_channels,
            keypoint_channels=self.keypoint_channels,
        )
        if self.width % self.num_heads:
            raise ValueError(
                f"VisionConfig.width={self.width} must be divisible by num_heads={self.num_heads}."
            )


@dataclass(frozen=True)
class TokenizerConfig:
    """No-download tokenizers for models trained from scratch: `bytes` (one token per UTF-8 byte) or `words`
    (one per word, hashed into `vocab_size - 3` buckets: ~4x shorter prompts); `sentencepiece`: a local
    PaliGemma `tokenizer.model`."""

    kind: str = "sentencepiece"
    path: str | None = None
    vocab_size: int = 257_152  # rows of the LLM token embedding

    def __post_init__(self) -> None:
        _check_choice("tokenizer.kind", self.kind, TOKENIZERS)
        _check_positive("TokenizerConfig", vocab_size=self.vocab_size)
        if self.kind == "bytes" and self.vocab_size < BYTE_VOCAB_SIZE:
            raise ValueError(
                f"tokenizer.vocab_size={self.vocab_size} is too small for the byte tokenizer; "
                f"set it to at least {BYTE_VOCAB_SIZE}."
            )
        if self.kind == "words" and self.vocab_size < _MIN_WORD_VOCAB_SIZE:
            raise ValueError(
                f"tokenizer.vocab_size={self.vocab_size} leaves too few hash buckets for the word tokenizer "
                f"(distinct words would collide); use at least {_MIN_WORD_VOCAB_SIZE}, e.g. {WORD_VOCAB_SIZE}."
            )


@dataclass(frozen=True)
class IARConfig:
    """Implicit Action Reasoner: one token per LLM layer read from that layer's prefix K/V."""

    extractor: str = "downsample"
    kv_downsample_ratio: int = 2  # downsample: attention width = head_dim / ratio (official 2)
    projector_group_size: int = 3  # consecutive layers sharing one set of q/k/v/out projectors
    num_queries: int = 1  # learned queries per layer (official: 1 for downsample, 8 for learnable_queries)
    num_heads: int = 8

    def __post_init__(self) -> None:
        _check_choice("iar.extractor", self.extractor, EXTRACTORS)
        _check_positive(
            "IARConfig",
            kv_downsample_ratio=self.kv_downsample_ratio,
            projector_group_size=self.projector_group_size,
            num_queries=self.num_queries,
            num_heads=self.num_heads,
        )


@dataclass(frozen=True)
class AGPConfig:
    """Action-Guided Prediction: cross-attention of noisy action tokens to Z_ex / Z_im, then fusion."""

    num_heads: int = 4
    # Add the action tokens back after the fusion (tokens + fusion(...)). The official fusion has no such
    # path: its freshly initialised projections and the self-attention over the H action tokens (uniform at
    # init) hand the expert a near-constant input ~3,600x smaller (at the small width), so an expert trained
    # from scratch first has to relearn which noisy action is which. Off by default: on `sim` it lowered
    # the held-out action loss but not closed-loop success (README, "Samples per CPU-minute").
    skip: bool = False

    def __post_init__(self) -> None:
        _check_positive("AGPConfig", num_heads=self.num_heads)


@dataclass(frozen=True)
class FlowConfig:
    """Flow matching: t ~ Beta(alpha, beta) * scale + offset (t=1 is noise); sinusoidal time features."""

    time_beta_alpha: float = 1.5
    time_beta_beta: float = 1.0
    time_scale: float = 0.999
    time_offset: float = 0.001
    min_period: float = 4e-3
    max_period: float = 4.0

    def __post_init__(self) -> None:
        if self.time_beta_alpha <= 0 or self.time_beta_beta <= 0:
            raise ValueError("flow.time_beta_alpha and flow.time_beta_beta must be > 0.")
        if not (
            self.time_offset >= 0.0 and self.time_offset + self.time_scale <= 1.0 and self.time_scale > 0
        ):
            raise ValueError(
                "flow time must stay in (0, 1]: need time_scale > 0, time_offset >= 0 and "
                f"time_offset + time_scale <= 1 (got {self.time_offset} + {self.time_scale})."
            )
        if not 0 < self.min_period < self.max_period:
            raise ValueError("flow: need 0 < min_period < max_period.")


@dataclass(frozen=True)
class AuxConfig:
    """Environment-state targets (acot/model/aux.py): `env_state` regresses the dataset's
    observation.environment_state (privileged simulator state, `dim` wide) from the prefix K/V (training
    only); `env_state_token` estimates it from the image tokens and feeds the estimate as a prefix token;
    `env_state_guide` regresses it like `env_state` and feeds the estimate to the EAR and action streams."""

    kind: str = "none"
    dim: int = 0  # width of observation.environment_state (the benchmark's spec.features.env_state_dim)
    weight: float = 1.0  # added to the loss as weight * MSE of the normalised state
    num_queries: int = 4
    num_heads: int = 4  # env_state_token's attention over the image tokens (must divide llm.width)
    hidden: int = 256
    # env_state_token: fraction of training samples whose token carries the true E instead of the estimate,
    # so the policy learns to rely on the token as it would on a sensor (inference always uses the estimate)
    teacher_forcing: float = 0.0
    # env_state_guide: std of the Gaussian noise added in training to what is fed (estimate or truth), in
    # normalised units (z-score 0.3 is ~1 cm of the sim object offsets, the estimate's train-to-held-out gap)
    feed_noise: float = 0.0
    # env_state_guide: what training feeds (+ the noise): the head's `estimate`, or the true E (`truth`), so the
    # input is informative from the first step; inference always feeds the estimate
    feed_source: str = "estimate"

    def __post_init__(self) -> None:
        _check_choice("aux.kind", self.kind, AUX_KINDS)
        _check_positive(
            "AuxConfig", num_queries=self.num_queries, num_heads=self.num_heads, hidden=self.hidden
        )
        if self.kind != "none" and (not isinstance(self.dim, int) or self.dim < 1):
            raise ValueError(
                f"aux.kind={self.kind!r} needs aux.dim, the width of observation.environment_state "
                f"(got {self.dim!r}); set model.aux.dim to the benchmark's spec.features.env_state_dim."
            )
        if not self.weight > 0:
            raise ValueError(
                f"aux.weight must be > 0, got {self.weight!r}; use aux.kind=none to turn it off."
            )
        if not 0.0 <= self.teacher_forcing < 1.0:
            raise ValueError(
                f"aux.teacher_forcing must be in [0, 1), got {self.teacher_forcing!r}: it is the fraction of "
                "training samples whose estimate token carries the true state (1 would never train on the estimate)."
            )
        if self.teacher_forcing > 0 and self.kind != "env_state_token":
            raise ValueError(
                f"aux.teacher_forcing={self.teacher_forcing} needs aux.kind=env_state_token (only that kind feeds "
                f"an estimate token to force); got aux.kind={self.kind!r}."
            )
        if not (isinstance(self.feed_noise, (int, float)) and self.feed_noise >= 0):
            raise ValueError(f"aux.feed_noise must be a number >= 0, got {self.feed_noise!r}.")
        _check_choice("aux.feed_source", self.feed_source, FEED_SOURCES)
        if self.feed_source != "estimate" and self.kind != "env_state_guide":
            raise ValueError(
                f"aux.feed_source={self.feed_source!r} needs aux.kind=env_state_guide; got aux.kind={self.kind!r}."
            )
        if self.feed_noise > 0 and self.kind != "env_state_guide":
            raise ValueError(
                f"aux.feed_noise={self.feed_noise} needs aux.kind=env_state_guide (only that kind feeds its estimate "
                f"to the action expert); got aux.kind={self.kind!r}."
            )


@dataclass(frozen=True)
class FreezeConfig:
    """What is not trained. The official default ("Frozen") freezes the LLM and its embedder."""

    llm: bool = False
    embedder: bool = False
    vision: bool = False
    ear_expert: bool = False
    action_expert: bool = False
    frozen_dtype: str = "bfloat16"  # storage dtype of frozen weights on GPU (see freeze.cast_frozen)

    def __post_init__(self) -> None:
        _check_choice("freeze.frozen_dtype", self.frozen_dtype, FROZEN_DTYPES)


@dataclass(frozen=True)
class ModelConfig:
    variant: str = "ear_iar"
    action_dim: int = 32
    action_horizon: int = 10  # H
    ref_horizon: int = 15  # H_ref (coarse trajectory, stride 2 over the same window)
    state_dim: int = 32
    state_mode: str = "none"  # none | discrete (256 bins in the prompt) | continuous (one prefix token)
    image_keys: tuple[str, ...] = ("observation.images.front", "observation.images.wrist")
    image_size: int = 224
    max_token_len: int = 200
    tokenizer: TokenizerConfig = field(default_factory=TokenizerConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    llm: GemmaConfig = GEMMA_2B
    ear_expert: GemmaConfig = GEMMA_300M
    action_expert: GemmaConfig = GEMMA_300M
    iar: IARConfig = field(default_factory=IARConfig)
    agp: AGPConfig = field(default_factory=AGPConfig)
    flow: FlowConfig = field(default_factory=FlowConfig)
    aux: AuxConfig = field(default_factory=AuxConfig)
    freeze: FreezeConfig = field(default_factory=FreezeConfig)

    @property
    def uses_ear(self) -> bool:
        return self.variant in ("ear", "ear_iar")

    @property
    def uses_iar(self) -> bool:
        return self.variant in ("iar", "ear_iar")

    @property
    def image_tokens(self) -> int:
        """Tokens per camera: the stem's grid plus the keypoint tokens."""
        vision = self.vision
        keypoint_tokens = (
            vision.keypoints if vision.keypoint_readout == "tokens" else min(vision.keypoints, 1)
        )
        return (self.image_size // vision.patch_size) ** 2 + keypoint_tokens

    def __post_init__(self) -> None:
        _check_choice("variant", self.variant, VARIANTS)
        _check_choice("state_mode", self.state_mode, STATE_MODES)
        _check_positive(
            "ModelConfig",
            action_dim=self.action_dim,
            action_horizon=self.action_horizon,
            ref_horizon=self.ref_horizon,
            state_dim=self.state_dim,
            image_size=self.image_size,
            max_token_len=self.max_token_len,
        )
        if not self.image_keys or len(set(self.image_keys)) != len(self.image_keys):
            raise ValueError(
                f"image_keys must be a non-empty list of distinct names, got {self.image_keys!r}."
            )
        if self.image_size % self.vision.patch_size:
            raise ValueError(
                f"image_size={self.image_size} must be a multiple of vision.patch_size={self.vision.patch_size}."
            )
        for name in ("ear_expert", "action_expert"):
            expert: GemmaConfig = getattr(self, name)
            for attr in ("depth", "num_heads", "num_kv_heads", "head_dim"):
                if getattr(expert, attr) != getattr(self.llm, attr):
                    raise ValueError(
                        f"{name}.{attr}={getattr(expert, attr)} differs from llm.{attr}="
                        f"{getattr(self.llm, attr)}; experts share the LLM's per-layer attention, so set "
                        f"{name}.{attr}={getattr(self.llm, attr)}."
                    )
        if self.action_expert.width % self.agp.num_heads:
            raise ValueError(
                f"agp.num_heads={self.agp.num_heads} must divide action_expert.width={self.action_expert.width}."
            )
        if self.uses_iar:
            self._validate_iar()
        if self.aux.kind == "env_state_token" and self.llm.width % self.aux.num_heads:
            raise ValueError(
                f"aux.num_heads={self.aux.num_heads} must divide llm.width={self.llm.width} (the estimator "
                "attends over the image tokens at the LLM width)."
            )

    def _validate_iar(self) -> None:
        iar, llm = self.iar, self.llm
        if llm.depth % iar.projector_group_size:
            divisors = [g for g in range(1, llm.depth + 1) if llm.depth % g == 0]
            raise ValueError(
                f"iar.projector_group_size={iar.projector_group_size} must divide llm.depth={llm.depth} "
                f"(layers share projectors in equal groups); choose one of {divisors}."
            )
        if iar.extractor == "downsample":
            if llm.head_dim % iar.kv_downsample_ratio:
                raise ValueError(
                    f"iar.kv_downsample_ratio={iar.kv_downsample_ratio} must divide llm.head_dim={llm.head_dim}."
                )
            attn_dim = llm.head_dim // iar.kv_downsample_ratio
        else:
            attn_dim = iar.num_heads * llm.head_dim
        if attn_dim % iar.num_heads:
            raise ValueError(
                f"IAR attention width {attn_dim} (head_dim / kv_downsample_ratio) must be divisible by "
                f"iar.num_heads={iar.num_heads}; lower iar.num_heads or the ratio."
            )


# ---------------------------------------------------------------------------------------------------------
# Plain-dict boundary (Hydra `model` node <-> ModelConfig)
# ---------------------------------------------------------------------------------------------------------


def _apply_overrides(base: Any, overrides: Mapping[str, Any], path: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(base)}
    changes: dict[str, Any] = {}
    for key, value in overrides.items():
        if key not in fields:
            close = difflib.get_close_matches(key, list(fields), n=1)
            hint = f" Did you mean {close[0]!r}?" if close else f" Valid keys: {', '.join(fields)}."
            raise ValueError(f"unknown model config key {path + key!r}.{hint}")
        current = getattr(base, key)
        if dataclasses.is_dataclass(current):
            if not isinstance(value, Mapping):
                raise ValueError(
                    f"model config key {path + key!r} is a section; give a mapping, not {value!r}."
                )
            changes[key] = _apply_overrides(current, value, f"{path}{key}.")
        elif isinstance(current, tuple):
            changes[key] = tuple(value)
        else:
            changes[key] = value
    return dataclasses.replace(base, **changes)


def model_config_from_dict(d: Mapping[str, Any] | None) -> ModelConfig:
    """`{"preset": "small", "variant": "ear", "iar": {...}}` -> the preset with those overrides applied.

    Without `preset` the overrides apply to `ModelConfig()` (the full official shape), which is what
    `model_config_to_dict` writes, so the two round-trip.
    """
    from acot.model.presets import get_preset

    d = dict(d or {})
    preset = d.pop("preset", None)
    base = get_preset(preset) if preset is not None else ModelConfig()
    return _apply_overrides(base, d, "")


def model_config_to_dict(cfg: ModelConfig) -> dict[str, Any]:
    """JSON-ready dict of every field (tuples become lists)."""

    def plain(value: Any) -> Any:
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    return plain(dataclasses.asdict(cfg))
