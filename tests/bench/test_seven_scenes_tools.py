"""bench/seven_scenes_diagnosis.py's depth warp and nearest-ray oracle, and bench/seven_scenes_probe.py's config
overrides, by hand."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from seven_scenes_diagnosis import (  # noqa: E402
    Calibration,
    RawFrame,
    left_half_colour_correction,
    nearest_ray_image,
    warp_mse,
)
from seven_scenes_probe import with_overrides  # noqa: E402

from lens_core.cameras import Intrinsics  # noqa: E402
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


SMALL = Intrinsics(64, 48, 50.0, 50.0, 32.0, 24.0)


def small_wall_frame(centre_x: float, offset: float = 0.0, depth: float = 2.0) -> RawFrame:
    """plane_frame's wall seen by SMALL (50 px focal, 64 x 48): pixel u sees X = centre_x + 2 (u - 32) / 50. The
    colour is the wall's plus `offset`; the depth map reads `depth` everywhere (less than 2: an occluder)."""
    v, u = np.mgrid[0:48, 0:64] + 0.5
    x, y = centre_x + 2 * (u - 32) / 50, 2 * (v - 24) / 50
    colour = np.stack([0.5 + 0.1 * x, 0.5 + 0.1 * y, np.full_like(x, 0.5)], axis=-1) + offset
    pose = np.eye(4)
    pose[0, 3] = centre_x
    return RawFrame(colour=colour, depth=np.full((48, 64), depth), pose=pose)


def test_nearest_ray_oracle_takes_the_closest_source_that_sees_the_point():
    target = small_wall_frame(0.0)
    near_source, far_source = small_wall_frame(0.1), small_wall_frame(0.3, offset=0.2)
    image, mask = nearest_ray_image(target, [far_source, near_source], SMALL)
    # Seen from any wall point, the camera 0.1 m away subtends a smaller angle to the target's ray than the one
    # 0.3 m away, so its (true) colour wins wherever it sees the point. The wall point of target pixel u lands at
    # u - 0.1 / 2 * 50 = u - 2.5 there, inside the frame for centres u >= 3: columns 0-2 are left unseen, unless
    # the far camera sees them, and it sees even less (u - 7.5). Scored: 61 of 64 columns = 0.953125.
    assert mask.mean() == pytest.approx(61 / 64)
    assert not mask[:, :3].any()
    assert np.abs(image[mask] - target.colour[mask]).max() < 1e-12
    # The near camera's depth map shows an occluder 1 m away: it does not see the wall, so the far camera's colour
    # (0.2 too bright) fills in, where it sees the wall: u - 7.5 >= 0.5, columns 8-63, 56 / 64 = 0.875.
    occluded = small_wall_frame(0.1, depth=1.0)
    image, mask = nearest_ray_image(target, [far_source, occluded], SMALL)
    assert mask.mean() == pytest.approx(56 / 64)
    np.testing.assert_allclose(image[mask] - target.colour[mask], 0.2, atol=1e-12)


def test_nearest_ray_blend_averages_the_closest_sources_that_see_the_point():
    target = small_wall_frame(0.0)
    image, mask = nearest_ray_image(target, [small_wall_frame(0.3, offset=0.2), small_wall_frame(0.1)], SMALL,
                                    blend=2)
    # Columns 8-63: both cameras see the wall, mean offset (0 + 0.2) / 2 = 0.1. Columns 3-7: only the near one, 0.
    np.testing.assert_allclose(image[:, 8:] - target.colour[:, 8:], 0.1, atol=1e-12)
    np.testing.assert_allclose(image[:, 3:8] - target.colour[:, 3:8], 0.0, atol=1e-12)
    assert mask.mean() == pytest.approx(61 / 64)


def test_left_half_colour_map_removes_a_gain_and_offset_only_it_explains():
    # A 2 x 4 image whose truth is u / 4 in every channel (columns 0, 0.25, 0.5, 0.75), rendered as 0.5 truth + 0.1.
    truth = np.broadcast_to((np.arange(4) / 4)[None, :, None], (2, 4, 3)).copy()
    rendered = 0.5 * truth + 0.1
    # Right half as rendered: errors 0.5 - 0.35 = 0.15 and 0.75 - 0.475 = 0.275, MSE (0.0225 + 0.075625) / 2.
    raw, corrected = left_half_colour_correction(rendered, truth, np.ones((2, 4), dtype=bool))
    assert raw == pytest.approx(0.0490625)
    # The gain 2 and offset -0.2 fitted on the left half's columns 0 and 0.25 undo the rendering exactly.
    assert corrected == pytest.approx(0.0, abs=1e-20)


def test_probe_overrides_parse_each_field_as_its_type_and_name_a_bad_one():
    config = with_overrides(preset("fast"), ["train.lambda_depth=10", "field.transient_dim=0",
                                             "sampling.perturb=false"])
    assert (config.train.lambda_depth, config.field.transient_dim, config.sampling.perturb) == (10.0, 0, False)
    assert isinstance(config.field.transient_dim, int)
    with pytest.raises(SystemExit, match="train.nope=1"):
        with_overrides(preset("fast"), ["train.nope=1"])
