"""Flow matching (openpi convention: t = 1 is pure noise, t = 0 is data).

x_t = t * noise + (1 - t) * x, target velocity u = noise - x; sampling integrates dx/dt = v from t = 1 to 0
with fixed-step Euler. `FlowHead` is the per-expert glue: action in/out projections and the time MLP whose
output conditions the expert through adaRMS (pi0.5).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from acot.model.config import FlowConfig


def sample_time(batch: int, cfg: FlowConfig, device: torch.device) -> Tensor:
    """t ~ Beta(alpha, beta) * scale + offset, [b] float32 (seeded by torch's global generator)."""
    beta = torch.distributions.Beta(
        torch.tensor(cfg.time_beta_alpha, device=device), torch.tensor(cfg.time_beta_beta, device=device)
    )
    return beta.sample((batch,)) * cfg.time_scale + cfg.time_offset


def interpolate(x: Tensor, noise: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
    """x, noise [b, n, a], t [b] -> (x_t, u_t), both [b, n, a]."""
    t = t[:, None, None]
    return t * noise + (1.0 - t) * x, noise - x


def time_embedding(t: Tensor, dim: int, min_period: float, max_period: float, precision: str = "float64") -> Tensor:
    """Sine-cosine features of scalar times: t [b] -> [b, dim] float32.

    The angles reach 2 pi t / min_period (~1570 rad): computed in float32, as officially, they carry rounding
    errors of ~1e-4 rad, so the float64 default is the more exact of the two (FlowConfig.time_precision)."""
    if precision == "float32":  # the official posemb_sincos, op for op
        fraction = torch.linspace(0.0, 1.0, dim // 2, device=t.device, dtype=torch.float32)
        period = min_period * (max_period / min_period) ** fraction
        angles = t.float()[:, None] * (1.0 / period * 2 * math.pi)[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)
    fraction = torch.linspace(0.0, 1.0, dim // 2, device=t.device, dtype=torch.float64)
    period = min_period * (max_period / min_period) ** fraction
    angles = (2.0 * math.pi / period)[None, :] * t.double()[:, None]
    return torch.cat([angles.sin(), angles.cos()], dim=-1).float()


def euler_sample(
    velocity: Callable[[Tensor, Tensor], Tensor], noise: Tensor, steps: int, precision: str = "float64"
) -> Tensor:
    """Integrate from t = 1 (noise [b, n, a]) to t = 0 in `steps` equal Euler steps.

    Step i runs at t = 1 - i / steps, computed exactly (`precision` float64) or, as the official loop does,
    by adding dt to a float32 clock (float32: t drifts by ~1e-7, which the time features' highest frequency
    turns into ~1e-4 rad)."""
    if steps < 1:
        raise ValueError(f"need at least one denoising step, got {steps}.")
    x = noise
    dt = -1.0 / steps
    clock = np.float32(1.0)  # the official float32 clock, on the host (no device sync)
    for i in range(steps):
        value = float(clock) if precision == "float32" else 1.0 + i * dt
        t = torch.full((noise.shape[0],), value, device=noise.device, dtype=torch.float32)
        x = x + dt * velocity(x, t)
        clock = clock + np.float32(dt)
    return x


class FlowHead(nn.Module):
    """Projections between action space [.., a] and an expert's width w, plus the adaRMS time MLP."""

    def __init__(self, action_dim: int, width: int, cfg: FlowConfig):
        super().__init__()
        if width % 2:
            raise ValueError(f"expert width {width} must be even for sine-cosine time features.")
        self.cfg = cfg
        self.in_proj = nn.Linear(action_dim, width)
        self.out_proj = nn.Linear(width, action_dim)
        self.time_mlp_in = nn.Linear(width, width)
        self.time_mlp_out = nn.Linear(width, width)

    def embed(self, x_t: Tensor, t: Tensor) -> tuple[Tensor, Tensor]:
        """x_t [b, n, a], t [b] -> tokens [b, n, w], adaRMS condition [b, w]."""
        cfg = self.cfg
        features = time_embedding(t, self.in_proj.out_features, cfg.min_period, cfg.max_period, cfg.time_precision)
        cond = F.silu(self.time_mlp_out(F.silu(self.time_mlp_in(features))))
        return self.in_proj(x_t), cond

    def velocity(self, hidden: Tensor) -> Tensor:
        """Expert output [b, n, w] -> velocity [b, n, a] in float32 (the loss is computed in fp32)."""
        return self.out_proj(hidden).float()
