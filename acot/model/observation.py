"""The model's typed input, built from a raw batch dict at one boundary (`Observation.from_batch`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from acot.model.config import ModelConfig
from acot.model.tokenizer import PromptTokenizer, tokenize_prompts


@dataclass(frozen=True)
class Observation:
    images: dict[str, Tensor]  # camera name -> [b, 3, S, S] float in [-1, 1]
    image_masks: dict[str, Tensor]  # camera name -> [b] bool (False: camera absent, its tokens are masked)
    tokenized_prompt: Tensor  # [b, T] long
    tokenized_prompt_mask: Tensor  # [b, T] bool
    state: Tensor | None = None  # [b, s] normalised (consumed by the continuous-state token)
    state_mask: Tensor | None = None  # [b] bool, False: the state token is masked (train-time state dropout)

    @property
    def batch_size(self) -> int:
        return self.tokenized_prompt.shape[0]

    def to(self, device: torch.device | str) -> Observation:
        return Observation(
            images={k: v.to(device) for k, v in self.images.items()},
            image_masks={k: v.to(device) for k, v in self.image_masks.items()},
            tokenized_prompt=self.tokenized_prompt.to(device),
            tokenized_prompt_mask=self.tokenized_prompt_mask.to(device),
            state=None if self.state is None else self.state.to(device),
            state_mask=None if self.state_mask is None else self.state_mask.to(device),
        )

    @classmethod
    def from_batch(
        cls,
        batch: Mapping[str, Any],
        cfg: ModelConfig,
        tokenizer: PromptTokenizer,
        *,
        state_key: str = "observation.state",
        task_key: str = "task",
    ) -> Observation:
        """From a LeRobot-style batch: `cfg.image_keys` images [b, 3, H, W] (uint8, or float in [0, 1]),
        optional `<image key>_mask` [b] bool, `task` list[str], optional normalised state [b, s<=state_dim]
        and its optional `<state key>_mask` [b] bool (continuous state only).

        Images are resized (with padding, keeping aspect) to `cfg.image_size` and mapped to [-1, 1]. A camera
        missing from the batch becomes a black, masked image; at least one must be present.
        """
        if task_key not in batch:
            raise ValueError(f"batch has no {task_key!r} (the language instruction per sample).")
        tasks = list(batch[task_key])
        b = len(tasks)
        present = [k for k in cfg.image_keys if k in batch]
        if not present:
            raise ValueError(
                f"batch has none of the model's cameras {cfg.image_keys}; it has {sorted(batch)}."
            )
        device = batch[present[0]].device
        images, masks = {}, {}
        for key in cfg.image_keys:
            if key in batch:
                images[key] = _to_model_image(batch[key], cfg.image_size)
                masks[key] = batch.get(f"{key}_mask", torch.ones(b, dtype=torch.bool, device=device)).bool()
            else:
                images[key] = torch.full((b, 3, cfg.image_size, cfg.image_size), -1.0, device=device)
                masks[key] = torch.zeros(b, dtype=torch.bool, device=device)

        state = state_mask = None
        if cfg.state_mode != "none":
            if state_key not in batch:
                raise ValueError(f"state_mode={cfg.state_mode!r} needs {state_key!r} in the batch.")
            state = batch[state_key].float()
            if state.shape[-1] > cfg.state_dim:
                raise ValueError(
                    f"state has {state.shape[-1]} dims, more than model state_dim={cfg.state_dim}."
                )
            state = F.pad(state, (0, cfg.state_dim - state.shape[-1]))
            if f"{state_key}_mask" in batch:
                if cfg.state_mode != "continuous":
                    raise ValueError(
                        f"{state_key}_mask needs state_mode='continuous' (the prompt has no mask)"
                    )
                state_mask = torch.as_tensor(batch[f"{state_key}_mask"], device=device).bool()
        tokens, token_mask = tokenize_prompts(
            tokenizer, tasks, cfg.max_token_len, states=state if cfg.state_mode == "discrete" else None
        )
        return cls(images, masks, tokens.to(device), token_mask.to(device), state, state_mask)


def _to_model_image(image: Tensor, size: int) -> Tensor:
    """[b, 3, H, W] uint8 or float in [0, 1] -> float [b, 3, size, size] in [-1, 1]."""
    if image.ndim != 4 or image.shape[1] != 3:
        raise ValueError(f"images must be [b, 3, H, W] (channels first), got {tuple(image.shape)}.")
    image = image.float() / 255.0 if image.dtype == torch.uint8 else image.float()
    h, w = image.shape[-2:]
    if (h, w) != (size, size):
        scale = size / max(h, w)
        nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
        image = F.interpolate(image, size=(nh, nw), mode="bilinear", align_corners=False, antialias=True)
        pad_h, pad_w = size - nh, size - nw
        image = F.pad(image, (pad_w // 2, pad_w - pad_w // 2, pad_h // 2, pad_h - pad_h // 2), value=0.0)
    return image * 2.0 - 1.0
