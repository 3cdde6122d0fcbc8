"""Test-to-training coverage (`lens scene info`): hand-made cameras and the real 7-Scenes subset."""

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from lens_core.cameras import make_pose
from lens_core.cli import main
from lens_core.datasets import load_scene
from lens_core.lens.coverage import nearest_camera_statistics

SEVEN_SCENES = Path(__file__).resolve().parents[3] / "shared" / "data" / "7scenes-redkitchen-subset"


def turned_about_y(degrees: float) -> np.ndarray:
    a = np.radians(degrees)
    return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])


def test_statistics_of_hand_placed_cameras():
    # Reference cameras at x = 0 and x = 1 looking along +z. Queries: 0.2 from the first turned by 30 deg
    # about y, 0.1 from the second turned by 10 deg, 0.4 from the second, straight. Distances 0.2, 0.1, 0.4:
    # median 0.2, p90 = 0.2 + 0.8 x (0.4 - 0.2) = 0.36 (linear interpolation), max 0.4; angles 30, 10, 0:
    # median 10 deg. Metric scale 2 m per unit doubles the distances.
    reference = np.stack([make_pose(np.eye(3), [0.0, 0, 0]), make_pose(np.eye(3), [1.0, 0, 0])])
    query = np.stack([make_pose(turned_about_y(30), [0.2, 0, 0]), make_pose(turned_about_y(10), [1.0, 0.1, 0]),
                      make_pose(np.eye(3), [1.0, 0, 0.4])])
    stats = nearest_camera_statistics(query, reference)
    assert stats.cameras == 3 and stats.unit == "scene units"
    assert stats.median_distance == pytest.approx(0.2) and stats.p90_distance == pytest.approx(0.36)
    assert stats.max_distance == pytest.approx(0.4) and stats.median_axis_angle_deg == pytest.approx(10.0)
    metric = nearest_camera_statistics(query, reference, metric_scale=2.0)
    assert metric.median_distance == pytest.approx(0.4) and metric.unit == "m"
    with pytest.raises(ValueError, match="query poses"):
        nearest_camera_statistics(np.zeros((2, 3, 3)), reference)


@pytest.mark.skipif(not SEVEN_SCENES.is_dir(), reason="../shared/data/7scenes-redkitchen-subset missing")
def test_redkitchen_subset_test_cameras_are_a_median_0_2_m_from_training():
    # The figures the issue quotes, measured from the pose files (seq-02 test against seq-01 train).
    scene = load_scene(SEVEN_SCENES)
    stats = nearest_camera_statistics(scene.poses[scene.indices("test")], scene.poses[scene.indices("train")],
                                      scene.metric_scale)
    assert stats.cameras == 40
    assert stats.median_distance == pytest.approx(0.205, abs=0.001)
    assert stats.p90_distance == pytest.approx(0.324, abs=0.001)
    assert stats.median_axis_angle_deg == pytest.approx(12.74, abs=0.01)
    # `lens scene info` prints the same.
    result = CliRunner().invoke(main, ["scene", "info", str(SEVEN_SCENES)], catch_exceptions=False)
    assert result.exit_code == 0, result.output
    printed = json.loads(result.output)["test_to_nearest_train"]
    assert printed["median_distance"] == pytest.approx(stats.median_distance)
    assert printed["median_axis_angle_deg"] == pytest.approx(stats.median_axis_angle_deg) and printed["unit"] == "m"
