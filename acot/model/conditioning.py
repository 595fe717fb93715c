"""Conditioning extensions: what a recipe may add to the ACoT model beside the paper's components.

One small interface, chosen by ``model.conditioning.kind`` (the recipe's choice; the policy never branches on
the kind). An extension may add

    to the prefix    a token per camera, computed inside the vision tower (``keypoints``, built with the VLM)
    to the suffix    per-observation vectors added to the EAR and action streams' tokens and adaRMS
                     conditions (``read`` returns them as ``Reading.inputs``; ``feed`` adds them to a stream)
    to the loss      a term over *batch extras*, dataset features it trains on that a policy never needs
                     at inference (``Reading.loss``; the extras arrive as one dict, ``compute_loss(extras=)``)

and may return estimates beside the actions (``Reading.outputs``, e.g. ``env_state``, in normalised units).

Kinds:
    none           the official model
    object_state   the embedded ``sim`` recipe (docs/experiments/sim-log.md): spatial-softmax keypoints, one
                   summary token per camera, whose coordinates also go to the suffix; and a head that
                   regresses the environment state E (each object's offset from the gripper,
                   observation.environment_state) from the last LLM layer's prefix K/V. The suffix reads E:
                   the true E plus ``feed_noise`` Gaussian noise in training, the head's (detached) estimate
                   in evaluation and at inference. The loss adds ``weight`` * MSE of the normalised E.

Feeds follow diffusion_policy's observation conditioning of its denoiser (FiLM-like): the suffix streams
otherwise see the observation only through attention over the prefix tokens.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acot.model.config import ModelConfig
from acot.model.gemma import KVCache
from acot.model.keypoints import KeypointSummary

Stream = tuple[Tensor, Tensor]  # (tokens [b, n, w], adaRMS condition [b, w])


@dataclass
class Reading:
    """What an extension read from one prefix pass."""

    inputs: dict[str, Tensor] = field(default_factory=dict)  # [b, f] each: fed to the suffix streams
    outputs: dict[str, Tensor] = field(default_factory=dict)  # [b, f] each: returned by sample_actions
    loss: Tensor | None = None  # scalar, unweighted (the `aux` metric); added as weight * loss
    loss_per_sample: Tensor | None = None  # [b]


class NoConditioning(nn.Module):
    """`none`: the official model."""

    weight = 0.0

    def late_init(self) -> list[nn.Module]:
        return []

    def read(self, prefix_keypoints: Tensor | None, cache: KVCache, prefix_mask: Tensor, extras) -> Reading:
        return Reading()

    def feed(self, stream: str, tokens: Stream, inputs: dict[str, Tensor]) -> Stream:
        return tokens


class SuffixFeed(nn.Module):
    """[n, f] -> an additive term of a stream's tokens [n, m, w] and of its condition [n, w], per stream."""

    def __init__(self, cfg: ModelConfig, dim: int):
        super().__init__()
        widths = {"action": cfg.action_expert.width}
        if cfg.uses_ear:
            widths["ear"] = cfg.ear_expert.width
        self.to_tokens = nn.ModuleDict({name: nn.Linear(dim, w) for name, w in widths.items()})
        self.to_cond = nn.ModuleDict({name: nn.Linear(dim, w) for name, w in widths.items()})

    def forward(self, stream: str, tokens: Tensor, cond: Tensor, fed: Tensor) -> Stream:
        """tokens [n, m, w], cond [n, w], fed [n, f] (rows aligned with the tokens') -> (tokens, cond)."""
        return (
            tokens + self.to_tokens[stream](fed).to(tokens.dtype)[:, None, :],
            cond + self.to_cond[stream](fed).to(cond.dtype),
        )


class EnvStateHead(nn.Module):
    """Prefix cache -> the estimated normalised environment state [b, e]: learned queries attend over the
    last LLM layer's prefix K/V (which have passed through every prefix layer, so fitting them shapes all of
    them), an MLP reads the pooled values out."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c, d = cfg.conditioning, cfg.llm.head_dim
        self.queries = nn.Parameter(torch.empty(c.num_queries, d))  # [q, d]
        self.readout = nn.Sequential(
            nn.Linear(c.num_queries * d, c.hidden), nn.GELU(), nn.Linear(c.hidden, c.env_state_dim)
        )
        nn.init.normal_(self.queries, std=0.02)

    def forward(self, cache: KVCache, prefix_mask: Tensor) -> Tensor:  # -> [b, e]
        keys = cache.keys[-1].mean(dim=1)  # [b, T, d] (K/V heads averaged, as in the IAR)
        values = cache.values[-1].mean(dim=1)
        q = self.queries.expand(keys.shape[0], *self.queries.shape)  # [b, q, d]
        pooled = F.scaled_dot_product_attention(q, keys, values, attn_mask=prefix_mask[:, None, :])
        return self.readout(pooled.flatten(1))


class ObjectStateConditioning(nn.Module):
    """`object_state`: keypoints (prefix token + suffix feed) and the environment-state head and feed."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        c = cfg.conditioning
        self.weight, self.feed_noise = c.weight, c.feed_noise
        self.state_head = EnvStateHead(cfg)
        self.state_feed = SuffixFeed(cfg, c.env_state_dim)
        # Built without drawing from the global RNG and initialised after the rest of the policy
        # (``late_init``): the order the published seeds were trained with, so a seed's weights stay theirs.
        with torch.random.fork_rng(devices=[]):
            self.keypoint_feed = SuffixFeed(cfg, len(cfg.image_keys) * c.keypoints * 2)

    def late_init(self) -> list[nn.Module]:
        return [self.keypoint_feed]

    def read(self, prefix_keypoints: Tensor | None, cache: KVCache, prefix_mask: Tensor, extras) -> Reading:
        """``prefix_keypoints`` [b, c * K * 2]; ``extras`` (training and validation; None when sampling):
        "env_state" [b, e] normalised, and optionally "feed_noise" [b, e] N(0, 1), the sample-keyed draws of
        acot/train/data.py (so a step uses no global RNG; drawn here when absent)."""
        assert prefix_keypoints is not None, "object_state builds the keypoints with the vision tower"
        estimate = self.state_head(cache, prefix_mask)  # [b, e]
        reading = Reading(outputs={"env_state": estimate})
        truth = None if extras is None else extras.get("env_state")
        if truth is not None:
            per_sample = (estimate.float() - truth.float()).pow(2).mean(dim=-1)
            reading.loss, reading.loss_per_sample = per_sample.mean(), per_sample
        # Training (a batch with E) feeds E itself, evaluation and sampling the estimate. Detached: the head
        # learns E from its own loss only, so the flow losses cannot trade the estimate's accuracy for a
        # shortcut. The noise stands for the gap between the estimate on training frames and on unseen ones,
        # which closed loop always meets.
        training = self.training and truth is not None
        fed = (truth.to(estimate.dtype) if training else estimate).detach()
        if training and self.feed_noise > 0:
            noise = None if extras is None else extras.get("feed_noise")
            fed = fed + self.feed_noise * (torch.randn_like(fed) if noise is None else noise.to(fed.dtype))
        reading.inputs = {"env_state": fed, "keypoints": prefix_keypoints}
        return reading

    def feed(self, stream: str, tokens: Stream, inputs: dict[str, Tensor]) -> Stream:
        tokens = self.state_feed(stream, *tokens, inputs["env_state"])
        # Not detached: the flow losses train the keypoint net through this path, as in diffusion_policy.
        return self.keypoint_feed(stream, *tokens, inputs["keypoints"])


def build_conditioning(cfg: ModelConfig) -> nn.Module:
    return ObjectStateConditioning(cfg) if cfg.conditioning.kind == "object_state" else NoConditioning()


def build_keypoints(cfg: ModelConfig) -> KeypointSummary | None:
    """The extension's part of the vision tower (its prefix token per camera), or None."""
    c = cfg.conditioning
    if c.kind != "object_state":
        return None
    return KeypointSummary(cfg.vision.width, c.keypoints, c.keypoint_channels, c.keypoint_temperature)
