"""CoordiNet's heteroscedastic pose loss (Moreau et al., WACV 2022; LENS sec. 3.5).

Per image, with d = t - t_hat, per-axis variances sigma_t,i^2 and the rotation angle theta:

    L = w_t * sum_i [ d_i^2 / sigma_t,i^2 + log sigma_t,i^2 ] + w_R * [ theta / sigma_R^2 + log sigma_R^2 ]

The translation sum runs over the three axes; a shared variance (translation_variances = 1)
enters each of the three terms, so L_t = |d|^2 / sigma_t^2 + 3 log sigma_t^2, the Gaussian
negative log-likelihood up to constants, and sigma_t^2 stays a per-axis variance. The batch
loss is the mean over images.

theta is the angle of the relative rotation, 2 acos(|<q, q_hat>|) in radians (DESIGN.md),
computed as 4 atan2(|q - s q_hat|, |q + s q_hat|) with s = sign(<q, q_hat>): for unit
quaternions |q - q_hat| = 2 sin(theta / 4) and |q + q_hat| = 2 cos(theta / 4). This form
is exact and has finite gradients everywhere, where acos' is infinite at theta = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F

from lens_core.regress.model import PosePrediction


@dataclass
class PoseLoss:
    """The batch loss and its parts (each a scalar tensor, mean over the batch)."""

    total: torch.Tensor
    """w_t * translation + w_R * rotation; the value optimised."""
    translation: torch.Tensor
    """sum_i d_i^2 / sigma_t,i^2 + log sigma_t,i^2."""
    rotation: torch.Tensor
    """theta / sigma_R^2 + log sigma_R^2."""
    translation_error: torch.Tensor
    """|t - t_hat|, normalised units (for logging; no uncertainty)."""
    rotation_error: torch.Tensor
    """theta in radians (for logging)."""


def quaternion_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """(..., 4), (..., 4) -> (...,) angle of the relative rotation in radians, in [0, pi]."""
    q1 = F.normalize(q1, dim=-1)
    q2 = F.normalize(q2, dim=-1)
    difference = torch.linalg.vector_norm(q1 - q2, dim=-1)  # 2 sin(theta' / 4), theta' the angle for +q2
    total = torch.linalg.vector_norm(q1 + q2, dim=-1)  # 2 cos(theta' / 4); -q2 swaps the two
    return 4 * torch.atan2(torch.minimum(difference, total), torch.maximum(difference, total))


def heteroscedastic_loss(
    prediction: PosePrediction,
    translation: torch.Tensor,
    quaternion: torch.Tensor,
    translation_weight: float = 1.0,
    rotation_weight: float = 1.0,
) -> PoseLoss:
    """The loss of `prediction` against true (B, 3) translations and (B, 4) quaternions."""
    if translation.shape != prediction.translation.shape or quaternion.shape != prediction.quaternion.shape:
        raise ValueError(
            f"targets: expected translation {tuple(prediction.translation.shape)} and quaternion "
            f"{tuple(prediction.quaternion.shape)}, got {tuple(translation.shape)} and {tuple(quaternion.shape)}"
        )
    squared = (translation - prediction.translation) ** 2  # (B, 3)
    log_var_t = prediction.translation_log_variance  # (B, 3)
    translation_term = (squared * torch.exp(-log_var_t) + log_var_t).sum(-1)  # (B,)
    angle = quaternion_angle(prediction.quaternion, quaternion)  # (B,)
    log_var_r = prediction.rotation_log_variance  # (B,)
    rotation_term = angle * torch.exp(-log_var_r) + log_var_r  # (B,)
    total = translation_weight * translation_term + rotation_weight * rotation_term
    return PoseLoss(
        total=total.mean(),
        translation=translation_term.mean(),
        rotation=rotation_term.mean(),
        translation_error=squared.sum(-1).sqrt().mean().detach(),
        rotation_error=angle.mean().detach(),
    )
