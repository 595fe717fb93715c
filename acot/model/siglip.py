"""SigLIP vision transformer (PaliGemma's image encoder, without the MAP pooling head).

Pre-LayerNorm ViT: SigLIP's non-overlapping patch convolution + learned position embeddings, `depth` blocks
of bidirectional attention and a tanh-GELU MLP, then a final LayerNorm. A conditioning extension may append a
keypoint summary token to each image's patches before the blocks (acot/model/keypoints.py). Names follow the HF/LeRobot layout
(`embeddings.patch_embedding` flattened to `patch_embedding`, `layers.{i}.self_attn.q_proj`, `mlp.fc1`, ...).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acot.model.config import VisionConfig
from acot.model.keypoints import KeypointSummary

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


class SigLIP(nn.Module):
    """images [b, 3, S, S] in [-1, 1] -> features [b, (S / patch)^2 (+ 1 keypoint token), width]."""

    def __init__(self, cfg: VisionConfig, image_size: int, keypoints: KeypointSummary | None = None):
        super().__init__()
        self.image_size = image_size
        num_patches = (image_size // cfg.patch_size) ** 2
        self.patch_embedding = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.position_embedding = nn.Embedding(num_patches, cfg.width)
        self.keypoints = keypoints  # None: SigLIP's layout
        self.layers = nn.ModuleList(SigLIPLayer(cfg) for _ in range(cfg.depth))
        self.post_layernorm = nn.LayerNorm(cfg.width, eps=_LN_EPS)

    def forward(self, images: Tensor) -> Tensor:
        return self.encode(images)[0]

    def encode(self, images: Tensor) -> tuple[Tensor, Tensor | None]:
        """-> (features [b, p (+ 1), w], the keypoints' (y, x) [b, K, 2] or None without keypoints)."""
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
            x = torch.cat([x, self.keypoints.embed(coords)], dim=1)  # [b, p + 1, w]
        for layer in self.layers:
            x = layer(x)
        return self.post_layernorm(x), coords
