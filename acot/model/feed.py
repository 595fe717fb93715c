"""Suffix feeds: observation features added straight to the EAR and action streams, beside their attention
over the prefix cache.

The suffix streams otherwise see the observation only through attention over ~100 prefix tokens (README:
camera reliance). A feed maps a per-observation vector [b, f] to an additive term of every token of a
stream and of its adaRMS condition (FiLM-like, as diffusion_policy conditions its denoiser on the
observation's features):

    EstimateFeed (aux.py)   model.aux.kind=env_state_guide: the aux head's estimate of the object offsets
    KeypointFeed            model.vision.keypoint_feed: every camera's spatial-softmax keypoints (y, x),
                            cameras * K * 2 numbers, with gradients into the keypoint net

Rows of the fed vector line up with the stream's rows (the policy repeats it per noise draw like the cache).
"""

from __future__ import annotations

from torch import Tensor, nn

from acot.model.config import ModelConfig


class SuffixFeed(nn.Module):
    """[n, f] -> an additive term of a stream's tokens [n, m, w] and of its condition [n, w], per stream."""

    def __init__(self, cfg: ModelConfig, dim: int):
        super().__init__()
        widths = {"action": cfg.action_expert.width}
        if cfg.uses_ear:
            widths["ear"] = cfg.ear_expert.width
        self.to_tokens = nn.ModuleDict({name: nn.Linear(dim, w) for name, w in widths.items()})
        self.to_cond = nn.ModuleDict({name: nn.Linear(dim, w) for name, w in widths.items()})

    def forward(self, stream: str, tokens: Tensor, cond: Tensor, fed: Tensor) -> tuple[Tensor, Tensor]:
        """tokens [n, m, w], cond [n, w], fed [n, f] (rows aligned with the tokens') -> (tokens, cond)."""
        return (
            tokens + self.to_tokens[stream](fed).to(tokens.dtype)[:, None, :],
            cond + self.to_cond[stream](fed).to(cond.dtype),
        )


class KeypointFeed(SuffixFeed):
    """`vision.keypoint_feed`: the prefix's keypoint coordinates [b, cameras * K * 2] into the suffix.

    Not detached (unlike the estimate): the flow losses train the keypoint net through this path, as in
    diffusion_policy, where the spatial softmax is trained by the action loss alone. An absent camera's
    coordinates are zeros (Prefix.keypoints), the image centre, and its mask is not otherwise fed.
    """

    def __init__(self, cfg: ModelConfig):
        super().__init__(cfg, keypoint_feed_dim(cfg))


def keypoint_feed_dim(cfg: ModelConfig) -> int:
    return len(cfg.image_keys) * cfg.vision.keypoints * 2


def build_keypoint_feed(cfg: ModelConfig) -> KeypointFeed | None:
    return KeypointFeed(cfg) if cfg.vision.keypoint_feed else None
