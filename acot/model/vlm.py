"""Prefix embedding of the PaliGemma-style VLM: camera images + prompt (+ an optional state token).

The LLM layers themselves live in the shared decoder (gemma.MultiExpertGemma, stream "llm"): one
`decoder.prefill` over these tokens yields the per-layer K/V cache that the EAR, the action expert and the
IAR all read.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from acot.model.conditioning import build_keypoints
from acot.model.config import ModelConfig
from acot.model.observation import Observation
from acot.model.siglip import SigLIP


@dataclass(frozen=True)
class Prefix:
    tokens: Tensor  # [b, T, w_llm], T = cameras * image_tokens + max_token_len (+ 1 state token)
    mask: Tensor  # [b, T] bool, False for absent cameras and prompt padding
    # [b, c * K * 2] every camera's keypoint (y, x) in [-1, 1], zeros for absent cameras (conditioning)
    keypoints: Tensor | None = None


class VLM(nn.Module):
    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.image_keys = cfg.image_keys
        width = cfg.llm.width
        self.vision = SigLIP(cfg.vision, cfg.image_size, build_keypoints(cfg))
        self.projector = nn.Linear(cfg.vision.width, width)
        self.embedder = nn.Embedding(cfg.tokenizer.vocab_size, width)
        self.embed_scale = math.sqrt(width)  # Gemma scales token embeddings by sqrt(width); images are not
        # pi0-style continuous state: one prefix token, so the experts and the IAR all see it through the
        # cache. (The discrete-state mode writes the state into the prompt instead; see tokenizer.py.)
        self.state_proj = nn.Linear(cfg.state_dim, width) if cfg.state_mode == "continuous" else None

    def forward(self, obs: Observation) -> Prefix:
        b = obs.batch_size
        images = torch.stack([obs.images[k] for k in self.image_keys], dim=1)  # [b, c, 3, S, S]
        features, coords = self.vision.encode(images.flatten(0, 1))  # [b * c, p, w_vis], [b * c, K, 2]
        patches = self.projector(features)  # [b * c, p, w]
        num_patches = patches.shape[1]
        image_tokens = patches.reshape(b, -1, patches.shape[-1])  # [b, c * p, w]
        camera_mask = torch.stack([obs.image_masks[k] for k in self.image_keys], dim=1)  # [b, c]
        keypoints = None
        if coords is not None:
            present = camera_mask[:, :, None, None].to(coords.dtype)
            keypoints = (coords.reshape(b, len(self.image_keys), *coords.shape[1:]) * present).flatten(1)
        image_mask = camera_mask.repeat_interleave(num_patches, dim=1)  # [b, c * p]

        text_tokens = self.embedder(obs.tokenized_prompt) * self.embed_scale  # [b, t, w]
        tokens = [image_tokens, text_tokens]
        masks = [image_mask, obs.tokenized_prompt_mask]
        if self.state_proj is not None:
            if obs.state is None:
                raise ValueError("state_mode='continuous' needs Observation.state.")
            tokens.append(self.state_proj(obs.state)[:, None, :])
            if obs.state_mask is None:
                masks.append(torch.ones(b, 1, dtype=torch.bool, device=obs.state.device))
            else:
                masks.append(obs.state_mask[:, None])
        return Prefix(torch.cat(tokens, dim=1), torch.cat(masks, dim=1), keypoints)
