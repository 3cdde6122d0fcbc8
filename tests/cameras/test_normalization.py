"""Scene <-> NeRF normalisation and unit conversions, by hand."""

import numpy as np
import pytest

from lens_core.cameras import SceneNormalization, make_pose


def test_fit_cameras_centres_and_scales():
    # Box of the centres: x in [0, 4], y in [-1, 1] -> mid (2, 0, 0); the farthest centre is 2
    # away, so radius 1 needs scale 1/2.
    norm = SceneNormalization.fit_cameras(np.array([[0, 0, 0], [4, 0, 0], [2, 1, 0], [2, -1, 0]]), metric_scale=1.0)
    assert norm.centre == (2.0, 0.0, 0.0) and norm.scale == pytest.approx(0.5)
    np.testing.assert_allclose(norm.points_to_nerf([4, 0, 0]), [1, 0, 0])
    np.testing.assert_allclose(norm.points_from_nerf(norm.points_to_nerf([[3, 2, 1]])), [[3, 2, 1]])
    pose = make_pose(np.eye(3), [4, 2, 0])
    np.testing.assert_allclose(norm.poses_to_nerf(pose)[:3, 3], [1, 1, 0])
    np.testing.assert_allclose(norm.poses_from_nerf(norm.poses_to_nerf(pose)), pose)


def test_density_and_length_units():
    # scale 0.5 NeRF units per scene unit: sigma 10 per NeRF unit is 5 per scene unit
    # (one scene unit holds half a NeRF unit of path).
    norm = SceneNormalization((0, 0, 0), scale=0.5, metric_scale=0.25)
    assert norm.density_from_nerf(10.0) == pytest.approx(5.0)
    # 0.25 m per scene unit: 1 m = 4 scene units; 20 per metre = 5 per scene unit.
    assert norm.metres_to_scene(1.0) == pytest.approx(4.0)
    assert norm.density_metric_to_scene(20.0) == pytest.approx(5.0)
    assert SceneNormalization.from_dict(norm.to_dict()) == norm
    # Unknown metric scale: values are taken as scene units.
    assert SceneNormalization().metres_to_scene(3.0) == 3.0


def test_bad_scale_is_named():
    with pytest.raises(ValueError, match="normalization.scale"):
        SceneNormalization(scale=0.0)
    with pytest.raises(ValueError, match="normalization.metric_scale"):
        SceneNormalization(metric_scale=-1.0)
