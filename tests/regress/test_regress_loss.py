"""The heteroscedastic loss and the rotation angle against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lens_core.cameras import quaternion_angle_deg
from lens_core.regress import PosePrediction, heteroscedastic_loss, quaternion_angle

torch.set_num_threads(1)

IDENTITY = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
# 90 degrees about z: (cos 45, 0, 0, sin 45).
QUARTER_TURN_Z = torch.tensor([[math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)]], dtype=torch.float64)


def prediction(translation=(1.0, 2.0, 2.0), quaternion=IDENTITY, log_var_t=(0.0, 0.0, 0.0), log_var_r=0.0):
    return PosePrediction(
        translation=torch.tensor([translation], dtype=torch.float64),
        quaternion=quaternion,
        translation_log_variance=torch.tensor([log_var_t], dtype=torch.float64),
        rotation_log_variance=torch.tensor([log_var_r], dtype=torch.float64),
    )


ORIGIN = torch.zeros(1, 3, dtype=torch.float64)


def test_translation_term_with_unit_variance_is_the_squared_distance():
    # d = (1, 2, 2): 1 + 4 + 4 = 9, and log 1 = 0 per axis. Rotation exact: theta = 0, log 1 = 0.
    loss = heteroscedastic_loss(prediction(), ORIGIN, IDENTITY)
    assert loss.translation.item() == pytest.approx(9.0, abs=1e-9)
    assert loss.rotation.item() == pytest.approx(0.0, abs=1e-6)
    assert loss.total.item() == pytest.approx(9.0, abs=1e-6)
    assert loss.translation_error.item() == pytest.approx(3.0)  # |(1, 2, 2)| = 3


def test_translation_term_with_variance_e_adds_one_per_axis():
    # sigma^2 = e on each axis: 1/e + 4/e + 4/e + 3 * log e = 9/e + 3 = 6.31091...
    loss = heteroscedastic_loss(prediction(log_var_t=(1.0, 1.0, 1.0)), ORIGIN, IDENTITY)
    assert loss.translation.item() == pytest.approx(9 / math.e + 3, abs=1e-9)


def test_translation_term_with_per_axis_variances():
    # sigma^2 = (1, 2, 4): 1/1 + 4/2 + 4/4 = 4, plus log 1 + log 2 + log 4 = 3 log 2; total 6.07944...
    loss = heteroscedastic_loss(prediction(log_var_t=(0.0, math.log(2), math.log(4))), ORIGIN, IDENTITY)
    assert loss.translation.item() == pytest.approx(4 + 3 * math.log(2), abs=1e-9)


def test_rotation_term_for_a_quarter_turn():
    # theta = 90 deg = pi/2 rad; with sigma_R^2 = 1: pi/2 + 0; with sigma_R^2 = 2: pi/4 + log 2 = 1.47855...
    exact_t = prediction(translation=(0.0, 0.0, 0.0), quaternion=QUARTER_TURN_Z)
    assert heteroscedastic_loss(exact_t, ORIGIN, IDENTITY).rotation.item() == pytest.approx(math.pi / 2, abs=1e-9)
    wide = prediction(translation=(0.0, 0.0, 0.0), quaternion=QUARTER_TURN_Z, log_var_r=math.log(2))
    loss = heteroscedastic_loss(wide, ORIGIN, IDENTITY)
    assert loss.rotation.item() == pytest.approx(math.pi / 4 + math.log(2), abs=1e-9)
    assert loss.total.item() == pytest.approx(math.pi / 4 + math.log(2), abs=1e-9)


def test_rotation_angle_ignores_the_quaternion_sign_and_reaches_pi():
    # -q is the same rotation: still 90 deg. (0, 1, 0, 0) is a half turn about x: 180 deg = pi.
    assert quaternion_angle(QUARTER_TURN_Z, -IDENTITY).item() == pytest.approx(math.pi / 2, abs=1e-9)
    assert quaternion_angle(-QUARTER_TURN_Z, IDENTITY).item() == pytest.approx(math.pi / 2, abs=1e-9)
    half_turn = torch.tensor([[0.0, 1.0, 0.0, 0.0]], dtype=torch.float64)
    assert quaternion_angle(half_turn, IDENTITY).item() == pytest.approx(math.pi, abs=1e-9)


def test_weights_and_batch_mean():
    # Image 1: translation 9, rotation pi/2; image 2 exact (0 and 0). Weights 2 and 0.5:
    # per image 2 * 9 + 0.5 * pi/2 = 18.785..., and 0; batch mean = half of that.
    batch = PosePrediction(
        translation=torch.tensor([[1.0, 2.0, 2.0], [0.0, 0.0, 0.0]], dtype=torch.float64),
        quaternion=torch.cat([QUARTER_TURN_Z, IDENTITY]),
        translation_log_variance=torch.zeros(2, 3, dtype=torch.float64),
        rotation_log_variance=torch.zeros(2, dtype=torch.float64),
    )
    loss = heteroscedastic_loss(batch, torch.zeros(2, 3, dtype=torch.float64), torch.cat([IDENTITY, IDENTITY]),
                                translation_weight=2.0, rotation_weight=0.5)
    assert loss.total.item() == pytest.approx((2 * 9 + 0.5 * math.pi / 2) / 2, abs=1e-9)
    assert loss.translation.item() == pytest.approx(4.5, abs=1e-9)


def test_angle_matches_the_project_metric_and_has_finite_gradients_at_zero():
    rng = np.random.default_rng(3)
    q1, q2 = rng.normal(size=(50, 4)), rng.normal(size=(50, 4))
    ours = np.degrees(quaternion_angle(torch.from_numpy(q1), torch.from_numpy(q2)).numpy())
    np.testing.assert_allclose(ours, quaternion_angle_deg(q1, q2), atol=1e-6)
    # acos would give an infinite derivative at theta = 0; the atan2 form stays finite.
    q = torch.tensor([[0.3, -0.5, 0.1, 0.8]], dtype=torch.float64, requires_grad=True)
    angle = quaternion_angle(q, q.detach().clone())
    angle.sum().backward()
    assert angle.item() == pytest.approx(0.0, abs=1e-7)
    assert torch.isfinite(q.grad).all()


def test_mismatched_targets_are_named():
    with pytest.raises(ValueError, match="targets: expected translation"):
        heteroscedastic_loss(prediction(), torch.zeros(2, 3, dtype=torch.float64), IDENTITY)
