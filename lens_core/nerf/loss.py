"""The NeRF-W loss (NeRF-W eq. 13, with the coarse term of eq. 4) and PSNR.

Per ray, with target colour C, fine colour C_f, coarse colour C_c, composited uncertainty
beta and K transient densities sigma^tau_k:
  L = ||C - C_f||^2 / (2 beta^2) + log(beta^2) / 2 + lambda_u / K sum_k sigma^tau_k + ||C - C_c||^2 / 2.
As nerf_pl, squared errors are averaged over the colour channels and every term over the
batch, and a model without a transient head gets the plain 1/2 MSE for its fine colour.
(nerf_pl adds a constant 3 to the log term to keep it positive; it changes no gradient and
is left out here.)

Optional, not in NeRF-W: mip-NeRF 360's distortion loss (eq. 15), lambda_d times
  L_dist = sum_{i,j} w_i w_j |s_i - s_j| + 1/3 sum_i w_i^2 delta_i,
on the distances s = t / far normalised to [0, 1], which pulls each ray's weight into one
compact interval and so removes the semi-transparent fog that floats in a room's free space.

Optional, for scenes with depth maps: lambda_z times the mean over rays with a measurement of
|D - D*| / far, D the rendered depth sum_k w_k t_k and D* the measured distance along the ray.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from lens_core.nerf.model import RenderOutput


@dataclass
class NerfWLoss:
    """The terms of the NeRF-W loss for one batch; `total` is what is minimised."""

    total: Tensor
    """Sum of the terms below."""
    fine_colour: Tensor
    """||C - C_f||^2 / (2 beta^2), or ||C - C_f||^2 / 2 without a transient head."""
    coarse_colour: Tensor | None
    """||C - C_c||^2 / 2, hierarchical sampling only."""
    log_beta: Tensor | None
    """log(beta^2) / 2 = log beta, transient only."""
    transient_density: Tensor | None
    """lambda_u times the mean transient density, transient only."""
    mse: Tensor
    """Plain mean squared error of the fine colour (for PSNR; not minimised directly)."""
    distortion: Tensor | None = None
    """lambda_d times the mean distortion loss (mip-NeRF 360 eq. 15); None when lambda_d is 0."""
    depth: Tensor | None = None
    """lambda_z times the mean |D - D*| / far over rays with a measured depth; None without depth targets."""


def nerfw_loss(output: RenderOutput, target_rgb: Tensor, lambda_u: float, lambda_distortion: float = 0.0,
               far: float = 1.0, lambda_depth: float = 0.0, target_depth: Tensor | None = None) -> NerfWLoss:
    """The NeRF-W loss (eq. 13) of a rendered batch against (R, 3) target colours, plus lambda_distortion times
    the distortion loss on distances normalised by `far` when lambda_distortion > 0, plus lambda_depth times the
    depth term against (R,) measured distances (NaN: no measurement) when both are given."""
    squared = (output.rgb - target_rgb) ** 2  # (R, 3)
    coarse = None if output.coarse_rgb is None else 0.5 * ((output.coarse_rgb - target_rgb) ** 2).mean()
    if output.beta is None:
        fine, log_beta, transient = 0.5 * squared.mean(), None, None
    else:
        beta = output.beta[:, None]  # (R, 1)
        fine = (squared / (2.0 * beta**2)).mean()
        log_beta = torch.log(output.beta).mean()
        density = output.transient_density
        has_density = density is not None and density.numel() > 0
        transient = lambda_u * (density.mean() if has_density else output.beta.new_zeros(()))
    distortion = None
    if lambda_distortion > 0:
        if output.weights is None or output.t is None:
            raise ValueError("distortion loss: the render output carries no sample weights")
        distortion = lambda_distortion * distortion_loss(output.weights, output.t / far, output.deltas / far).mean()
    depth = None
    if lambda_depth > 0 and target_depth is not None:
        valid = torch.isfinite(target_depth)  # (R,)
        gap = (output.depth[valid] - target_depth[valid]).abs() / far
        depth = lambda_depth * (gap.mean() if gap.numel() else output.depth.new_zeros(()))
    total = fine
    for term in (coarse, log_beta, transient, distortion, depth):
        if term is not None:
            total = total + term
    return NerfWLoss(
        total=total, fine_colour=fine, coarse_colour=coarse, log_beta=log_beta, transient_density=transient,
        mse=squared.mean().detach(), distortion=distortion, depth=depth,
    )


def distortion_loss(weights: Tensor, s: Tensor, deltas: Tensor) -> Tensor:
    """(R,) mip-NeRF 360 eq. 15 per ray, for (R, S) weights at increasing midpoints s with interval lengths deltas.

    O(S) form of the double sum: for sorted s, sum_{i,j} w_i w_j |s_i - s_j| = 2 sum_i w_i (s_i W_i - M_i),
    with W_i = sum_{j<i} w_j and M_i = sum_{j<i} w_j s_j. Samples that were not evaluated carry w = 0.
    """
    w_before = torch.cumsum(weights, dim=-1) - weights  # (R, S) W_i
    ws_before = torch.cumsum(weights * s, dim=-1) - weights * s  # (R, S) M_i
    between = 2.0 * (weights * (s * w_before - ws_before)).sum(dim=-1)
    within = (weights**2 * deltas).sum(dim=-1) / 3.0
    return between + within


def psnr(mse: float) -> float:
    """Peak signal-to-noise ratio in dB for colours in [0, 1]: -10 log10(MSE)."""
    return math.inf if mse <= 0 else -10.0 * math.log10(mse)
