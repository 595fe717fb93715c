"""SigLIP vision transformer (PaliGemma's image encoder, without the MAP pooling head).

Pre-LayerNorm ViT: a stem that turns the image into a grid of tokens (SigLIP's non-overlapping patch
convolution, or a stack of 3x3 convolutions: `VisionConfig.stem`) + learned position embeddings, `depth` blocks
of bidirectional attention and a tanh-GELU MLP, then a final LayerNorm. Names follow the HF/LeRobot layout
(`embeddings.patch_embedding` flattened to `patch_embedding`, `layers.{i}.self_attn.q_proj`, `mlp.fc1`, ...).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acot.model.config import VisionConfig

_LN_EPS = 1e-6


class SigLIPAttention(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.num_heads = cfg.num_heads
        self.q_proj = nn.Linear(cfg.width, cfg.width)
        self.k_proj = nn.Linear(cfg.width, cfg.width)
        self.v_proj = nn.Linear(cfg.width, cfg.width)
        self.out_proj = nn.Linear(cfg.width, cfg.width)

    def forward(self, x: Tensor) -> Tensor:  # [b, p, w]
        b, p, w = x.shape

        def heads(t: Tensor) -> Tensor:
            return t.view(b, p, self.num_heads, w // self.num_heads).transpose(1, 2)

        out = F.scaled_dot_product_attention(
            heads(self.q_proj(x)), heads(self.k_proj(x)), heads(self.v_proj(x))
        )
        return self.out_proj(out.transpose(1, 2).reshape(b, p, w))


class SigLIPMLP(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.fc1 = nn.Linear(cfg.width, cfg.mlp_dim)
        self.fc2 = nn.Linear(cfg.mlp_dim, cfg.width)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(F.gelu(self.fc1(x), approximate="tanh"))


class SigLIPLayer(nn.Module):
    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.layer_norm1 = nn.LayerNorm(cfg.width, eps=_LN_EPS)
        self.self_attn = SigLIPAttention(cfg)
        self.layer_norm2 = nn.LayerNorm(cfg.width, eps=_LN_EPS)
        self.mlp = SigLIPMLP(cfg)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.self_attn(self.layer_norm1(x))
        return x + self.mlp(self.layer_norm2(x))


class ConvStem(nn.Module):
    """[b, 3, S, S] -> [b, width, S / patch, S / patch]: log2(patch) 3x3 stride-2 convolutions (GroupNorm,
    GELU; channels stem_channels, 2 * stem_channels, ... up to width), then a 1x1 convolution to the width.
    The same token grid as the patch stem, but each token's features are built from local,
    translation-equivariant filters."""

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        depth = int(math.log2(cfg.patch_size))
        channels = [3, *(min(cfg.width, cfg.stem_channels * 2**i) for i in range(depth))]
        layers: list[nn.Module] = []
        for c_in, c_out in zip(channels[:-1], channels[1:]):
            layers += [
                nn.Conv2d(c_in, c_out, 3, stride=2, padding=1),
                nn.GroupNorm(math.gcd(8, c_out), c_out),  # any channel count divides
                nn.GELU(),
            ]
        layers.append(nn.Conv2d(channels[-1], cfg.width, 1))
        self.layers = nn.Sequential(*layers)

    def forward(self, images: Tensor) -> Tensor:
        return self.layers(images)


class SpatialKeypoints(nn.Module):
    """[b, 3, S, S] -> [b, K, 2]: K spatial-softmax keypoints (Levine et al. 2016, "End-to-end training of
    deep visuomotor policies"), the expected (y, x) in [-1, 1] of each of K heatmaps.

    Two 3x3 convolutions at half resolution (`keypoint_channels` wide) give the heatmaps; a softmax over each
    map (with a learned temperature) weights the pixel coordinates. The coordinates are a smooth, sub-pixel
    function of where a feature is, which a patch token (one vector per 16 px square) has to learn to encode
    from data. Subclasses embed them as tokens (`VisionConfig.keypoint_readout`).

    A softmax over 1024 positions of small logits is nearly flat: every keypoint sits near the image centre
    and each logit's gradient is scaled by its ~1/1024 weight, so a net that starts so can stay so (three of
    four `sim` seeds did, README). `VisionConfig.keypoint_heat=standardized` fixes the maps' contrast
    instead: the net chooses where each map is high, the temperature alone how sharp it is (same suite mean
    over three seeds, less spread; `raw` is the library default, `sim`'s recipe standardizes).
    """

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        channels = cfg.keypoint_channels
        self.features = nn.Sequential(
            nn.Conv2d(3, channels, 3, stride=2, padding=1),
            nn.GroupNorm(math.gcd(8, channels), channels),
            nn.GELU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.GroupNorm(math.gcd(8, channels), channels),
            nn.GELU(),
            nn.Conv2d(channels, cfg.keypoints, 1),
        )
        self.heat = HEATS[cfg.keypoint_heat]
        self.log_temperature = nn.Parameter(torch.full((), math.log(cfg.keypoint_temperature)))

    def heatmaps(self, images: Tensor) -> Tensor:  # -> [b, K, S / 2, S / 2], what the softmax sees
        return self.heat(self.features(images))

    def coordinates(self, images: Tensor) -> Tensor:  # -> [b, K, 2] (y, x)
        return spatial_soft_argmax(self.heatmaps(images), self.log_temperature.exp())

    def forward(self, images: Tensor) -> Tensor:  # -> [b, K or 1, width], the tokens
        return self.embed(self.coordinates(images).to(images.dtype))

    def embed(self, coords: Tensor) -> Tensor:  # [b, K, 2] -> [b, K or 1, width]
        raise NotImplementedError

    def flatness(self, images: Tensor) -> Tensor:  # -> [b, K]
        """Entropy of each keypoint's softmax over its map, over the entropy of a flat one: 1 means the
        keypoint sits at the image centre whatever the image (the stuck state), ~0 one sharp peak."""
        heat = self.heatmaps(images).flatten(2).float() * self.log_temperature.exp()  # [b, K, n]
        log_weights = heat.log_softmax(dim=-1)
        entropy = -(log_weights.exp() * log_weights).sum(dim=-1)
        return entropy / math.log(heat.shape[-1])


class KeypointTokens(SpatialKeypoints):
    """`tokens`: [b, 3, S, S] -> [b, K, width], each keypoint embedded from its (y, x) plus a learned
    identity. K tokens per camera double a `small` camera's tokens (16 patches)."""

    def __init__(self, cfg: VisionConfig):
        super().__init__(cfg)
        self.coord_embedding = nn.Linear(2, cfg.width)
        self.identity_embedding = nn.Embedding(cfg.keypoints, cfg.width)

    def embed(self, coords: Tensor) -> Tensor:  # [b, K, 2] -> [b, K, width]
        return self.coord_embedding(coords) + self.identity_embedding.weight


class KeypointSummary(SpatialKeypoints):
    """`summary`: [b, 3, S, S] -> [b, 1, width], all 2K coordinates embedded by an MLP into one token per
    camera (the flat spatial-softmax feature of robomimic and diffusion_policy, as a token).

    Cheaper than `tokens` (a `sim` step ~15% less time, README: K tokens per camera lengthen the prefix that
    the LLM and every expert's attention read). Alone it lost closed-loop success, 26.7% against 54.4% (README):
    the action expert read positions better from one token per keypoint. With `keypoint_feed`, which hands
    every keypoint's coordinates to the suffix directly, it scored higher than K tokens per camera over four
    training seeds and is `sim`'s recipe (README, "One token per camera").
    """

    def __init__(self, cfg: VisionConfig):
        super().__init__(cfg)
        self.embedding = nn.Sequential(
            nn.Linear(2 * cfg.keypoints, cfg.width), nn.GELU(), nn.Linear(cfg.width, cfg.width)
        )

    def embed(self, coords: Tensor) -> Tensor:  # [b, K, 2] -> [b, 1, width]
        return self.embedding(coords.flatten(1))[:, None, :]


KEYPOINT_READOUTS: dict[str, type[SpatialKeypoints]] = {"tokens": KeypointTokens, "summary": KeypointSummary}


def standardize_heat(heat: Tensor, eps: float = 1e-5) -> Tensor:
    """heat [b, K, h, w] -> each map shifted and scaled to zero mean, unit variance over its h * w pixels
    (float32; a constant map becomes zeros, i.e. a flat softmax)."""
    flat = heat.flatten(2).float()
    mean, std = flat.mean(dim=-1, keepdim=True), flat.std(dim=-1, keepdim=True)
    return ((flat - mean) / (std + eps)).view_as(heat)


HEATS: dict[str, Callable[[Tensor], Tensor]] = {"standardized": standardize_heat, "raw": lambda heat: heat}


def spatial_soft_argmax(heat: Tensor, temperature: Tensor | float = 1.0) -> Tensor:
    """heat [b, K, h, w] -> [b, K, 2]: the expected (y, x) of softmax(temperature * heat) over each map, pixel
    centres spanning [-1, 1] (float32)."""
    h, w = heat.shape[-2:]
    weights = (heat.flatten(2).float() * temperature).softmax(dim=-1)  # [b, K, h * w]
    ys = torch.linspace(-1.0, 1.0, h, device=heat.device)
    xs = torch.linspace(-1.0, 1.0, w, device=heat.device)
    grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).reshape(h * w, 2)  # [h * w, (y, x)]
    return weights @ grid


def build_stem(cfg: VisionConfig) -> nn.Module:
    if cfg.stem == "conv":
        return ConvStem(cfg)
    return nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)


class SigLIP(nn.Module):
    """images [b, 3, S, S] in [-1, 1] -> features [b, (S / patch)^2 + keypoint tokens, width]."""

    def __init__(self, cfg: VisionConfig, image_size: int):
        super().__init__()
        self.image_size = image_size
        num_patches = (image_size // cfg.patch_size) ** 2
        self.patch_embedding = build_stem(cfg)  # [b, 3, S, S] -> [b, width, S / patch, S / patch]
        self.position_embedding = nn.Embedding(num_patches, cfg.width)
        # [b, K or 1, width] extra tokens per camera (vision.keypoint_readout); None: SigLIP's layout
        self.keypoints = KEYPOINT_READOUTS[cfg.keypoint_readout](cfg) if cfg.keypoints else None
        self.layers = nn.ModuleList(SigLIPLayer(cfg) for _ in range(cfg.depth))
        self.post_layernorm = nn.LayerNorm(cfg.width, eps=_LN_EPS)

    def forward(self, images: Tensor) -> Tensor:
        return self.encode(images)[0]

    def encode(self, images: Tensor) -> tuple[Tensor, Tensor | None]:
        """-> (features [b, p + K (or 1), w], the keypoints' (y, x) [b, K, 2] or None without keypoints)."""
        if images.shape[-2:] != (self.image_size, self.image_size):
            raise ValueError(
                f"images are {tuple(images.shape[-2:])}, the model expects {self.image_size}x{self.image_size}; "
                "resize them at the observation boundary (Observation.from_batch does)."
            )
        x = self.patch_embedding(images).flatten(2).transpose(1, 2)  # [b, p, w]
        x = x + self.position_embedding.weight
        coords = None
        if self.keypoints is not None:
            coords = self.keypoints.coordinates(images).to(images.dtype)  # [b, K, 2]
            x = torch.cat([x, self.keypoints.embed(coords)], dim=1)  # [b, p + K (or 1), w]
        for layer in self.layers:
            x = layer(x)
        return self.post_layernorm(x), coords
