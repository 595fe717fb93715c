"""Environment-state targets: privileged simulator state as a training signal for what the cameras show.

The action loss teaches a tower trained from scratch where objects are only through the noisy flow targets of
whole action chunks, and slowly. On `sim` the same policy given each object's offset from the gripper in its
state solves 88/90 suite trials after 10 minutes, against ~24% from 64 px images (README): reading positions
from pixels is the whole gap. Where the demos carry that state (``observation.environment_state``, E), these
components supervise it directly:

    none              no target (the official model; real-robot and LIBERO datasets have no E)
    env_state         training-only: learned queries attend over the last LLM layer's prefix K/V, an MLP
                      regresses E; the action expert reads the same K/V
    env_state_token   an estimator over the image tokens regresses E, and its estimate enters the prefix as
                      one more token (after the state token): a learned state estimator that the policy
                      conditions on at inference, when E itself is unknown; `aux.teacher_forcing` of the
                      training samples get the true E in that token instead
    env_state_guide   `env_state`'s head, whose estimate (detached, + `aux.feed_noise` Gaussian noise in
                      training) is also an input of the suffix: added to every noisy-action and EAR token and
                      to their adaRMS conditions (EstimateFeed), at inference too; `aux.feed_source=truth`
                      trains on the true E (+ the noise) instead. The prefix K/V encode the positions well
                      where the suffix, attending over ~100 prefix tokens, may not use them (README: camera
                      reliance ~0 in the bad seeds); given E itself as an input the same model solves the suite

All add ``aux.weight`` * the mean squared error of the normalised E to the loss. Inference, export and
serving never need E.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acot.model.config import ModelConfig
from acot.model.feed import SuffixFeed
from acot.model.gemma import KVCache


class EnvStateHead(nn.Module):
    """`env_state`: prefix cache -> predicted normalised environment state [b, e]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        aux, d = cfg.aux, cfg.llm.head_dim
        self.queries = nn.Parameter(torch.empty(aux.num_queries, d))  # [q, d]
        self.readout = nn.Sequential(
            nn.Linear(aux.num_queries * d, aux.hidden), nn.GELU(), nn.Linear(aux.hidden, aux.dim)
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.queries, std=0.02)

    def forward(self, estimate: Tensor | None, cache: KVCache, prefix_mask: Tensor) -> Tensor:  # -> [b, e]
        # The last layer's K/V have passed through every prefix layer, so fitting them shapes all of them.
        keys = cache.keys[-1].mean(dim=1)  # [b, T, d] (K/V heads averaged, as in the IAR)
        values = cache.values[-1].mean(dim=1)
        q = self.queries.expand(keys.shape[0], *self.queries.shape)  # [b, q, d]
        pooled = F.scaled_dot_product_attention(q, keys, values, attn_mask=prefix_mask[:, None, :])
        return self.readout(pooled.flatten(1))


class StateEstimator(nn.Module):
    """`env_state_token`, in the VLM: image tokens [b, n, w] -> estimated normalised E [b, e] and its prefix
    token [b, 1, w]. Multi-head attention of learned queries over the (valid) tokens of all cameras."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        aux, w = cfg.aux, cfg.llm.width
        self.num_heads = cfg.aux.num_heads
        self.queries = nn.Parameter(torch.empty(aux.num_queries, w))  # [q, w]
        self.k_proj, self.v_proj = nn.Linear(w, w), nn.Linear(w, w)
        self.readout = nn.Sequential(
            nn.Linear(aux.num_queries * w, aux.hidden), nn.GELU(), nn.Linear(aux.hidden, aux.dim)
        )
        self.token_proj = nn.Linear(aux.dim, w)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        nn.init.normal_(self.queries, std=0.02)

    def forward(
        self, image_tokens: Tensor, image_mask: Tensor, teacher: tuple[Tensor, Tensor] | None = None
    ) -> tuple[Tensor, Tensor]:
        """-> (estimate [b, e], token [b, 1, w]). ``teacher`` = (true E [b, e], forced [b] bool): forced
        samples' tokens carry the true E (training only; the estimate is still returned for the loss)."""
        b, n, w = image_tokens.shape

        def heads(x: Tensor) -> Tensor:  # [b, m, w] -> [b, h, m, w / h]
            return x.unflatten(-1, (self.num_heads, -1)).transpose(1, 2)

        q = heads(self.queries.expand(b, *self.queries.shape))
        k, v = heads(self.k_proj(image_tokens)), heads(self.v_proj(image_tokens))
        pooled = F.scaled_dot_product_attention(q, k, v, attn_mask=image_mask[:, None, None, :])
        estimate = self.readout(pooled.transpose(1, 2).flatten(1))  # [b, e]
        fed = estimate
        if teacher is not None:
            truth, forced = teacher
            fed = torch.where(forced[:, None], truth.to(estimate.dtype), estimate)
        return estimate, self.token_proj(fed)[:, None, :]


class EstimateFeed(SuffixFeed):
    """`env_state_guide`, in the suffix: the head's estimate [b, e] -> an additive term of every token of the
    action stream and of the EAR stream, and of each stream's adaRMS condition (acot/model/feed.py). The EAR
    needs it as much as the action expert: training hands the action expert the true coarse trajectory (Z_ex,
    teacher forcing), so at inference the positions reach the actions mostly through the EAR's own sample."""

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg, cfg.aux.dim)
        self.noise, self.source = cfg.aux.feed_noise, cfg.aux.feed_source

    def prepare(
        self, estimate: Tensor, truth: Tensor | None = None, noise: Tensor | None = None
    ) -> Tensor:  # [b, e] -> [b, e]
        """What the streams read: the estimate, or in training with feed_source=truth the true E [b, e], plus
        in training `feed_noise` times ``noise`` [b, e] (N(0, 1): training passes the sample-keyed draws of
        acot/train/data.py, so the step uses no global RNG; drawn here when None)."""
        if self.training and self.source == "truth":
            assert truth is not None, "feed_source=truth trains on the true environment state"
            estimate = truth.to(estimate.dtype)
        # Detached: the head learns E from its own loss only, so the flow losses cannot trade the estimate's
        # accuracy for a shortcut. The noise stands for the gap between the estimate on training frames and on
        # unseen ones (held-out aux MSE ~2x the training one, README), which closed loop always meets.
        fed = estimate.detach()
        if self.training and self.noise > 0:
            fed = fed + self.noise * (torch.randn_like(fed) if noise is None else noise.to(fed.dtype))
        return fed


class PrefixEstimate(nn.Module):
    """`env_state_token`'s loss side: the estimate the VLM's StateEstimator already put in the prefix."""

    def forward(self, estimate: Tensor | None, cache: KVCache, prefix_mask: Tensor) -> Tensor:
        assert estimate is not None, "the VLM builds a StateEstimator for env_state_token"
        return estimate


AUX_HEADS: dict[str, Callable[[ModelConfig], nn.Module]] = {
    "env_state": EnvStateHead,
    "env_state_token": lambda cfg: PrefixEstimate(),
    "env_state_guide": EnvStateHead,
}


def build_aux(cfg: ModelConfig) -> nn.Module | None:
    """The loss-side component: (prefix estimate, cache, prefix mask) -> predicted E [b, e]."""
    return None if cfg.aux.kind == "none" else AUX_HEADS[cfg.aux.kind](cfg)


def build_estimator(cfg: ModelConfig) -> StateEstimator | None:
    """The inference-side component, in the VLM: only `env_state_token` conditions the policy on E."""
    return StateEstimator(cfg) if cfg.aux.kind == "env_state_token" else None


def build_feed(cfg: ModelConfig) -> EstimateFeed | None:
    """The suffix side: only `env_state_guide` feeds the head's estimate to the action and EAR tokens."""
    return EstimateFeed(cfg) if cfg.aux.kind == "env_state_guide" else None


def aux_loss(prediction: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """(mean squared error over the batch, per sample [b]) of [b, e] predictions against [b, e] targets."""
    per_sample = (prediction.float() - target.float()).pow(2).mean(dim=-1)
    return per_sample.mean(), per_sample
