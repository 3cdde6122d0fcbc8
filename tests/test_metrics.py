"""Localization metrics against hand-computed errors."""

import numpy as np
import pytest

from lens_core.cameras import euler_xyz_to_matrix, make_pose
from lens_core.metrics import mean_of_medians, pose_errors


def test_pose_errors_by_hand():
    gt = np.stack([make_pose(np.eye(3), [0, 0, 0])] * 3)
    est = np.stack(
        [
            make_pose(np.eye(3), [3, 4, 0]),  # 5 m off (3-4-5 triangle), 0 deg
            make_pose(euler_xyz_to_matrix(np.radians([10, 0, 0])), [0, 0, 1]),  # 1 m, 10 deg
            make_pose(euler_xyz_to_matrix(np.radians([0, 0, 40])), [0, 0, 0]),  # 0 m, 40 deg
        ]
    )
    errors = pose_errors(est, gt)
    np.testing.assert_allclose(errors.translation_m, [5, 1, 0], atol=1e-12)
    np.testing.assert_allclose(errors.rotation_deg, [0, 10, 40], atol=1e-6)
    assert errors.median_translation_m == pytest.approx(1.0)
    assert errors.median_rotation_deg == pytest.approx(10.0)
    # Only frame 1 is within 1 m and 15 deg: 1 of 3.
    assert errors.fraction_within(1.0, 15.0) == pytest.approx(1 / 3)
    # Scene units of 0.5 m halve the translation error.
    assert pose_errors(est, gt, metric_scale=0.5).median_translation_m == pytest.approx(0.5)


def test_mean_of_medians():
    gt = np.stack([np.eye(4)] * 2)
    a = pose_errors(np.stack([make_pose(np.eye(3), [1, 0, 0]), make_pose(np.eye(3), [3, 0, 0])]), gt)  # median 2
    b = pose_errors(np.stack([make_pose(np.eye(3), [4, 0, 0])] * 2), gt)  # median 4
    assert mean_of_medians({"a": a, "b": b}).translation_m == pytest.approx(3.0)
    with pytest.raises(ValueError, match="per_scene"):
        mean_of_medians({})
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        pose_errors(np.eye(4), np.eye(4))
