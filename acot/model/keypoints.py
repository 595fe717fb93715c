"""Spatial-softmax keypoints: a small full-resolution conv net read as K expected image coordinates per camera.

Levine et al. 2016 ("End-to-end training of deep visuomotor policies"): two 3x3 convolutions at half
resolution give K heatmaps; each map is standardised (zero mean, unit variance over its pixels) and a softmax
with a learned temperature weights the pixel coordinates. The coordinates are a smooth, sub-pixel function of
where a feature is, which a patch token (one vector per 16 px square) has to learn to encode from data.

Part of the object-state conditioning (acot/model/conditioning.py). The vision tower appends the summary
token to each camera's patch tokens before its transformer layers (acot/model/siglip.py); the coordinates
themselves also go to the suffix streams. Why the maps are standardised, and why one token rather than K:
docs/experiments/sim-log.md.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class KeypointSummary(nn.Module):
    """images [b, 3, S, S] -> K keypoints' (y, x) [b, K, 2] and their summary token [b, 1, width]: all 2K
    coordinates embedded by an MLP (the flat spatial-softmax feature of robomimic and diffusion_policy, as a
    token)."""

    def __init__(self, width: int, keypoints: int, channels: int, temperature: float):
        super().__init__()
        self.features = nn.Sequential(
            nn.Conv2d(3, channels, 3, stride=2, padding=1),
            nn.GroupNorm(math.gcd(8, channels), channels),
            nn.GELU(),
            nn.Conv2d(channels, channels, 3, padding=1),
            nn.GroupNorm(math.gcd(8, channels), channels),
            nn.GELU(),
            nn.Conv2d(channels, keypoints, 1),
        )
        self.log_temperature = nn.Parameter(torch.full((), math.log(temperature)))
        self.embedding = nn.Sequential(nn.Linear(2 * keypoints, width), nn.GELU(), nn.Linear(width, width))

    def heatmaps(self, images: Tensor) -> Tensor:  # -> [b, K, S / 2, S / 2], what the softmax sees
        return standardize_heat(self.features(images))

    def coordinates(self, images: Tensor) -> Tensor:  # -> [b, K, 2] (y, x)
        return spatial_soft_argmax(self.heatmaps(images), self.log_temperature.exp())

    def embed(self, coords: Tensor) -> Tensor:  # [b, K, 2] -> [b, 1, width]
        return self.embedding(coords.flatten(1))[:, None, :]

    def flatness(self, images: Tensor) -> Tensor:  # -> [b, K]
        """Entropy of each keypoint's softmax over its map, over the entropy of a flat one: 1 means the
        keypoint sits at the image centre whatever the image (it follows nothing), ~0 one sharp peak."""
        heat = self.heatmaps(images).flatten(2).float() * self.log_temperature.exp()  # [b, K, n]
        log_weights = heat.log_softmax(dim=-1)
        entropy = -(log_weights.exp() * log_weights).sum(dim=-1)
        return entropy / math.log(heat.shape[-1])


def standardize_heat(heat: Tensor, eps: float = 1e-5) -> Tensor:
    """heat [b, K, h, w] -> each map shifted and scaled to zero mean, unit variance over its h * w pixels
    (float32; a constant map becomes zeros, i.e. a flat softmax). A softmax over ~1000 positions of a raw
    net's small logits is nearly flat and its gradients ~1/1000: a keypoint that starts at the centre can
    stay there. Standardised, the net chooses where a map is high, the temperature alone how sharp it is."""
    flat = heat.flatten(2).float()
    mean, std = flat.mean(dim=-1, keepdim=True), flat.std(dim=-1, keepdim=True)
    return ((flat - mean) / (std + eps)).view_as(heat)


def spatial_soft_argmax(heat: Tensor, temperature: Tensor | float = 1.0) -> Tensor:
    """heat [b, K, h, w] -> [b, K, 2]: the expected (y, x) of softmax(temperature * heat) over each map, pixel
    centres spanning [-1, 1] (float32)."""
    h, w = heat.shape[-2:]
    weights = (heat.flatten(2).float() * temperature).softmax(dim=-1)  # [b, K, h * w]
    ys = torch.linspace(-1.0, 1.0, h, device=heat.device)
    xs = torch.linspace(-1.0, 1.0, w, device=heat.device)
    grid = torch.stack(torch.meshgrid(ys, xs, indexing="ij"), dim=-1).reshape(h * w, 2)  # [h * w, (y, x)]
    return weights @ grid
