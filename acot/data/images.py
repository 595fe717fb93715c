"""Raw camera frames -> the dataset's upright frames at its image size: the one step conversion and evaluation
share, so a policy sees in closed loop what it was trained on.

Kept free of h5py, torch and LeRobot: env adapters import it inside simulator environments (LIBERO's own
venv) that have none of them.
"""

from __future__ import annotations

import numpy as np
from PIL import Image

from acot.data.spec import DatasetSpec


def fix_images(images: np.ndarray, spec: DatasetSpec) -> np.ndarray:
    """[T, H, W, 3] uint8 raw frames -> upright frames at ``spec.image_size``."""
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"expected [T, H, W, 3] RGB frames, got shape {images.shape}")
    if spec.features.image_fix == "rotate180":
        images = images[:, ::-1, ::-1]
    elif spec.features.image_fix == "flip_vertical":
        images = images[:, ::-1]
    h, w = spec.image_size
    if images.shape[1:3] != (h, w):
        images = np.stack([np.asarray(Image.fromarray(f).resize((w, h), Image.BILINEAR)) for f in images])
    return np.ascontiguousarray(images, dtype=np.uint8)
