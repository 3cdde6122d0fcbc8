"""Volume rendering: opacities, transmittance, weights and compositing (NeRF-W eq. 8-9, 12).

For samples k along a ray with density sigma_k and interval delta_k:
  alpha_k = 1 - exp(-sigma_k delta_k)
  T_k     = prod_{k' < k} (1 - alpha_k')          (exclusive; 1e-10 added as nerf_pl)
  w_k     = T_k alpha_k,   C = sum_k w_k c_k,   depth = sum_k w_k t_k,   acc = sum_k w_k.
NeRF-W eq. 8-9: with a transient density, T_k uses sigma + sigma^tau, and the static and
transient parts get their own weights T_k alpha(sigma_k delta_k), T_k alpha(sigma^tau_k delta_k).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class NerfWWeights:
    """Compositing weights of the static and transient parts along each ray (NeRF-W eq. 8)."""

    static: Tensor
    """(R, S) T_k alpha(sigma_k delta_k), T over the combined density."""
    transient: Tensor
    """(R, S) T_k alpha(sigma^tau_k delta_k)."""
    combined: Tensor
    """(R, S) T_k alpha((sigma_k + sigma^tau_k) delta_k), for depth and accumulation."""


def opacity(density: Tensor, deltas: Tensor) -> Tensor:
    """alpha = 1 - exp(-sigma delta), elementwise."""
    return 1.0 - torch.exp(-density * deltas)


def transmittance(alpha: Tensor) -> Tensor:
    """(R, S) opacities -> (R, S) exclusive transmittance T_k = prod_{k' < k} (1 - alpha_k' + 1e-10)."""
    shifted = torch.cat([torch.ones_like(alpha[:, :1]), 1.0 - alpha[:, :-1] + 1e-10], dim=-1)
    return torch.cumprod(shifted, dim=-1)


def render_weights(density: Tensor, deltas: Tensor) -> Tensor:
    """(R, S) weights w_k = T_k alpha_k of a single density field."""
    alpha = opacity(density, deltas)
    return transmittance(alpha) * alpha


def nerfw_weights(static_density: Tensor, transient_density: Tensor, deltas: Tensor) -> NerfWWeights:
    """Static and transient weights under the combined transmittance (NeRF-W eq. 8-9)."""
    combined_alpha = opacity(static_density + transient_density, deltas)
    t = transmittance(combined_alpha)  # (R, S)
    return NerfWWeights(
        static=t * opacity(static_density, deltas),
        transient=t * opacity(transient_density, deltas),
        combined=t * combined_alpha,
    )


def composite(weights: Tensor, values: Tensor) -> Tensor:
    """sum_k w_k v_k: weights (R, S) with values (R, S) -> (R,) or (R, S, C) -> (R, C)."""
    if values.dim() == weights.dim():
        return (weights * values).sum(dim=-1)
    return (weights[..., None] * values).sum(dim=-2)
