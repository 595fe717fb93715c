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
EXTRACTORS = ("downsample", "learnable_queries", "attention_pooling")
TOKENIZERS = ("bytes", "words", "sentencepiece")
FROZEN_DTYPES = ("bfloat16", "float32")
CONDITIONINGS = ("none", "object_state")
INIT_ALLOWANCES = ("missing", "shape_mismatch", "unexpected")
TIME_PRECISIONS = ("float64", "float32")
INIT_GLUES = ("independent", "official")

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

    def __post_init__(self) -> None:
        _check_positive(
            "VisionConfig",
            patch_size=self.patch_size,
            width=self.width,
            depth=self.depth,
            mlp_dim=self.mlp_dim,
            num_heads=self.num_heads,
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
    # learned queries per layer; None: the official count of the extractor (1 for downsample, 8 for
    # learnable_queries; attention_pooling's one query is the mean of the layer's keys)
    num_queries: int | None = None
    num_heads: int = 8
    # False: the official model, whose IAR pools over every prefix token, padding included (absent cameras,
    # prompt padding); the prefix pass then computes the padded tokens' K/V as the official one does. True
    # (ours): padded tokens are left out, so a prompt's padding length does not change the IAR's tokens.
    mask_padding: bool = True
    # std of the learned queries' N(0, std) init: 0.02 as the official loader gives every parameter missing
    # from pi0.5; the official model built from scratch (ACOTConfig.create) draws them N(0, 1)
    query_init_std: float = 0.02

    def __post_init__(self) -> None:
        _check_choice("iar.extractor", self.extractor, EXTRACTORS)
        if not (isinstance(self.query_init_std, int | float) and self.query_init_std > 0):
            raise ValueError(f"iar.query_init_std must be a number > 0, got {self.query_init_std!r}.")
        _check_positive(
            "IARConfig",
            kv_downsample_ratio=self.kv_downsample_ratio,
            projector_group_size=self.projector_group_size,
            num_heads=self.num_heads,
        )
        if self.num_queries is not None:
            _check_positive("IARConfig", num_queries=self.num_queries)

    @property
    def queries(self) -> int:
        """Learned queries per layer."""
        if self.num_queries is not None:
            return self.num_queries
        return 8 if self.extractor == "learnable_queries" else 1


@dataclass(frozen=True)
class AGPConfig:
    """Action-Guided Prediction: cross-attention of noisy action tokens to Z_ex / Z_im, then fusion."""

    num_heads: int = 4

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
    # True (ours): steps past the episode end (LeRobot's repeated last frame, flagged *_is_pad) are left out of
    # both flow losses. False: the official recipe, which trains on the repeated frame like any other.
    mask_padded_steps: bool = True
    # the sine-cosine time features: float64 (ours, exact to float32's last bit) or float32 (official, whose
    # angles of up to ~1570 rad round by ~1e-4 rad)
    time_precision: str = "float64"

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
        _check_choice("flow.time_precision", self.time_precision, TIME_PRECISIONS)


@dataclass(frozen=True)
class ConditioningConfig:
    """A conditioning extension beside the ACoT components (acot/model/conditioning.py), chosen by the recipe.

    `none` is the official model; `object_state` (the embedded `sim` recipe) adds spatial-softmax keypoints
    (a summary token per camera in the prefix; their coordinates into the suffix) and a head that regresses
    observation.environment_state, whose value the suffix also reads. It trains on that feature, so the
    benchmark must declare it (spec.features.env_state_keys); inference never needs it."""

    kind: str = "none"
    env_state_dim: int = (
        0  # width of observation.environment_state: the benchmark's spec.features.env_state_dim
    )
    weight: float = 1.0  # the loss adds weight * MSE of the normalised environment state
    num_queries: int = 4  # learned queries of the head over the last LLM layer's prefix K/V
    hidden: int = 256  # width of the head's readout MLP
    # std of the Gaussian noise added in training to the environment state the suffix reads, in normalised
    # units: the gap between the estimate on training frames and on unseen ones, which closed loop meets
    feed_noise: float = 0.0
    keypoints: int = 16  # spatial-softmax keypoints per camera (acot/model/keypoints.py)
    # width of the keypoint conv net: its two 3x3 layers run at half resolution, so their cost grows with its square
    keypoint_channels: int = 16
    keypoint_temperature: float = 2.0  # the softmax temperature at initialisation (learned after)

    def __post_init__(self) -> None:
        _check_choice("conditioning.kind", self.kind, CONDITIONINGS)
        _check_positive(
            "ConditioningConfig",
            num_queries=self.num_queries,
            hidden=self.hidden,
            keypoints=self.keypoints,
            keypoint_channels=self.keypoint_channels,
        )
        if self.kind != "none" and (not isinstance(self.env_state_dim, int) or self.env_state_dim < 1):
            raise ValueError(
                f"conditioning.kind={self.kind!r} trains on observation.environment_state and needs its width "
                f"(got env_state_dim={self.env_state_dim!r}): train on a benchmark that declares "
                "spec.features.env_state_keys / env_state_dim (e.g. sim), or set model.conditioning.kind=none."
            )
        if not self.weight > 0:
            raise ValueError(
                f"conditioning.weight must be > 0, got {self.weight!r}; use conditioning.kind=none to turn it off."
            )
        if not (isinstance(self.feed_noise, (int, float)) and self.feed_noise >= 0):
            raise ValueError(f"conditioning.feed_noise must be a number >= 0, got {self.feed_noise!r}.")
        if not self.keypoint_temperature > 0:
            raise ValueError(
                f"conditioning.keypoint_temperature={self.keypoint_temperature}: the initial softmax "
                "temperature must be > 0 (2.0 spans the standardised heatmaps' useful range)."
            )

    @property
    def extras(self) -> dict[str, int]:
        """Batch extras it trains on: name (a statistics entry and a batch key) -> width."""
        return {} if self.kind == "none" else {"env_state": self.env_state_dim}

    @property
    def draws(self) -> dict[str, int]:
        """Sample-keyed standard-normal draws it needs in training (acot/train/data.flow_draws): name -> width."""
        return {"feed_noise": self.env_state_dim} if self.kind != "none" and self.feed_noise > 0 else {}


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
    conditioning: ConditioningConfig = field(default_factory=ConditioningConfig)
    freeze: FreezeConfig = field(default_factory=FreezeConfig)
    # A LeRobot `pi05` safetensors checkpoint (a file, or a directory holding model.safetensors) that `acot
    # train` loads before the first step (acot/model/weights.py init_from_pi05). Keys it lacks or has in
    # another shape are errors unless `init_allow` names them: missing, shape_mismatch, unexpected.
    init: str | None = None
    init_allow: tuple[str, ...] = ()
    # How model.init leaves the new glue (IAR, AGP): `independent` N(0, 0.02) draws with zero biases (ours), or
    # `official`, as the official loader does for every parameter missing from pi0.5: N(0, 0.02) from one
    # fixed key, biases included, so glue of the same shape starts identical (official.official_glue_init)
    init_glue: str = "independent"

    @property
    def uses_ear(self) -> bool:
        return self.variant in ("ear", "ear_iar")

    @property
    def uses_iar(self) -> bool:
        return self.variant in ("iar", "ear_iar")

    @property
    def reads_prefix_padding(self) -> bool:
        """Whether a result depends on the padded prefix tokens' K/V (the official IAR pools over them)."""
        return self.uses_iar and not self.iar.mask_padding

    @property
    def image_tokens(self) -> int:
        """Tokens per camera: the patch grid, plus the conditioning's keypoint token."""
        keypoint_tokens = int(self.conditioning.kind == "object_state")
        return (self.image_size // self.vision.patch_size) ** 2 + keypoint_tokens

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
        unknown = [a for a in self.init_allow if a not in INIT_ALLOWANCES]
        if unknown:
            raise ValueError(f"init_allow={list(self.init_allow)}: {unknown} not in {INIT_ALLOWANCES}.")
        if self.init_allow and self.init is None:
            raise ValueError("init_allow relaxes the loading of model.init, which is not set.")
        _check_choice("init_glue", self.init_glue, INIT_GLUES)
        if self.init_glue != "independent" and self.init is None:
            raise ValueError(
                f"init_glue={self.init_glue!r} is how model.init initialises the glue, and model.init is not set."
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
            changes[key] = (value,) if isinstance(value, str) else tuple(value)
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
