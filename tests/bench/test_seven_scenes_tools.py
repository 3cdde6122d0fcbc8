"""bench/seven_scenes_diagnosis.py's depth warp and bench/seven_scenes_probe.py's config overrides, by hand."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from seven_scenes_diagnosis import Calibration, RawFrame, warp_mse  # noqa: E402
from seven_scenes_probe import with_overrides  # noqa: E402

from lens_core.datasets.seven_scenes import COLOUR_INTRINSICS, DEPTH_INTRINSICS  # noqa: E402
from lens_core.nerf.config import preset  # noqa: E402


def plane_frame(centre_x: float) -> RawFrame:
    """A camera at (centre_x, 0, 0) looking down +z at a wall 2 m away whose colour is linear in the wall's
    (X, Y): r = 0.5 + 0.1 X, g = 0.5 + 0.1 Y, b = 0.5. Pixel (u, v) (centres at +0.5) sees
    X = centre_x + 2 (u - 320) / 525, Y = 2 (v - 240) / 525, so bilinear sampling is exact."""
    v, u = np.mgrid[0:480, 0:640] + 0.5
    x, y = centre_x + 2 * (u - 320) / 525, 2 * (v - 240) / 525
    colour = np.stack([0.5 + 0.1 * x, 0.5 + 0.1 * y, np.full_like(x, 0.5)], axis=-1)
    pose = np.eye(4)
    pose[0, 3] = centre_x
    return RawFrame(colour=colour, depth=np.full((480, 640), 2.0), pose=pose)


def test_warp_of_a_wall_is_exact_with_the_right_calibration_and_not_with_a_wrong_focal():
    target, source = plane_frame(0.0), plane_frame(0.1)
    right = Calibration(525.0, COLOUR_INTRINSICS, np.eye(4), poses_of_depth_camera=False)
    # The source camera sits 0.1 m to the right: a wall point lands 0.1 / 2 * 525 = 26.25 px further left there,
    # where the source's colour is that of the same wall point.
    assert warp_mse(target, source, right) == pytest.approx(0.0, abs=1e-12)
    # Read at 585 px the points are lifted and projected at 585 px: the target pixel u samples itself, the source
    # pixel u - 0.1 / 2 * 585 = u - 29.25. There r = 0.5 + 0.1 (0.1 + 2 (u - 29.25 - 320) / 525), so red differs
    # from the target's 0.5 + 0.2 (u - 320) / 525 by 0.01 - 0.2 * 29.25 / 525 = -0.0011429 at every pixel; green
    # and blue agree. MSE over the 3 channels = 0.0011429^2 / 3 = 4.354e-7.
    wrong = Calibration(585.0, DEPTH_INTRINSICS, np.eye(4), poses_of_depth_camera=False)
    assert warp_mse(target, source, wrong) == pytest.approx(4.354e-7, rel=1e-3)


def test_probe_overrides_parse_each_field_as_its_type_and_name_a_bad_one():
    config = with_overrides(preset("fast"), ["train.lambda_depth=10", "field.transient_dim=0",
                                             "sampling.perturb=false"])
    assert (config.train.lambda_depth, config.field.transient_dim, config.sampling.perturb) == (10.0, 0, False)
    assert isinstance(config.field.transient_dim, int)
    with pytest.raises(SystemExit, match="train.nope=1"):
        with_overrides(preset("fast"), ["train.nope=1"])
