"""The NeRF-W loss (NeRF-W eq. 13, with the coarse term of eq. 4) and PSNR.

Per ray, with target colour C, fine colour C_f, coarse colour C_c, composited uncertainty
beta and K transient densities sigma^tau_k:
  L = ||C - C_f||^2 / (2 beta^2) + log(beta^2) / 2 + lambda_u / K sum_k sigma^tau_k + ||C - C_c||^2 / 2.
As nerf_pl, squared errors are averaged over the colour channels and every term over the
batch, and a model without a transient head gets the plain 1/2 MSE for its fine colour.
(nerf_pl adds a constant 3 to the log term to keep it positive; it changes no gradient and
is left out here.)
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


def nerfw_loss(output: RenderOutput, target_rgb: Tensor, lambda_u: float) -> NerfWLoss:
    """The NeRF-W loss (eq. 13) of a rendered batch against (R, 3) target colours."""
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
    total = fine
    for term in (coarse, log_beta, transient):
        if term is not None:
            total = total + term
    return NerfWLoss(
        total=total, fine_colour=fine, coarse_colour=coarse, log_beta=log_beta, transient_density=transient,
        mse=squared.mean().detach(),
    )


def psnr(mse: float) -> float:
    """Peak signal-to-noise ratio in dB for colours in [0, 1]: -10 log10(MSE)."""
    return math.inf if mse <= 0 else -10.0 * math.log10(mse)
