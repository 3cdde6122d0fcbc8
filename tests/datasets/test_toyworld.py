"""Toy world: exact geometry, density, camera paths, speed, determinism and the Scene round trip."""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from lens_core.cameras import Intrinsics, camera_rays, check_poses, rotation_angle_deg
from lens_core.datasets import load_scene
from lens_core.datasets.images import ImageFunction
from lens_core.datasets.toyworld import (
    Boxes,
    Geometry,
    ToyWorld,
    make_scene,
    make_world,
    poses_from_angles,
    toy_world_config,
    write_scene,
)
from lens_core.datasets.toyworld.geometry import cast_rays
from lens_core.datasets.toyworld.trajectories import camera_paths

# An odd-sized camera: pixel (row 60, column 80) has its centre (80.5, 60.5) on the optical axis.
ON_AXIS = Intrinsics.from_fov(161, 121, 60.0)
CENTRE = (60, 80)


@pytest.fixture(scope="module")
def outdoor() -> ToyWorld:
    return make_world("outdoor", n_train=120, n_test=40)


@pytest.fixture(scope="module")
def indoor() -> ToyWorld:
    return make_world("indoor", n_train=120, n_test=40)


@pytest.fixture(scope="module")
def bare_room() -> ToyWorld:
    """The indoor preset without props or clutter: the room shell and the table only."""
    return make_world("indoor", n_props=0, clutter=0, n_train=10, n_test=5)


def one_pose(centre, heading_deg: float, pitch_deg: float, roll_deg: float = 0.0) -> np.ndarray:
    angles = [np.radians([v]) for v in (heading_deg, pitch_deg, roll_deg)]
    return poses_from_angles(np.asarray(centre, dtype=np.float64)[None], *angles)[0]


# ---- hand-worked geometry -----------------------------------------------------------------


def test_ray_meets_a_turned_box_at_the_hand_computed_distance():
    # A cube of half size 1 centred at (5, 0, 1), turned 30 degrees about z. The ray along +x
    # through its centre crosses the near face (the plane 1 m from the centre, normal at 30
    # degrees to the ray) 1 / cos 30 = 1.1547 m before the centre: t = 5 - 1.1547 = 3.8453.
    boxes = Boxes(
        centres=np.array([[5.0, 0.0, 1.0]]),
        half_sizes=np.array([[1.0, 1.0, 1.0]]),
        yaws=np.radians([30.0]),
        solid_inside=np.array([True]),
        names=("cube",),
    )
    hits = cast_rays(Geometry(boxes=boxes, ground=True), np.array([[0.0, 0.0, 1.0]]), np.array([[1.0, 0.0, 0.0]]))
    assert hits.t[0] == pytest.approx(5.0 - 1.0 / np.cos(np.radians(30.0)), abs=1e-12)
    assert hits.box[0] == 0 and hits.face[0] == 0  # the -x face of the box's own frame
    # The normal is the box's -x axis turned by 30 degrees, facing back along the ray.
    np.testing.assert_allclose(hits.normal[0], [-np.cos(np.radians(30)), -np.sin(np.radians(30)), 0.0], atol=1e-12)


def test_ray_from_inside_a_box_meets_its_far_side_and_ground_is_below():
    # From the centre (0, 0, 2) of a 2 x 2 x 2 box spanning 1 < z < 3, a ray along +y leaves it
    # through y = 1 (t = 1); a ray straight down meets its floor z = 1 (t = 1) before the ground (t = 2).
    boxes = Boxes(np.array([[0.0, 0.0, 2.0]]), np.ones((1, 3)), np.zeros(1), np.array([False]), ("room",))
    hits = cast_rays(Geometry(boxes, ground=True), np.array([[0.0, 0.0, 2.0]]), np.array([[0, 1.0, 0], [0, 0, -1.0]]))
    np.testing.assert_allclose(hits.t, [1.0, 1.0])
    np.testing.assert_array_equal(hits.face, [3, 4])  # +y face, -z face


def test_centre_pixel_sees_the_wall_at_the_hand_computed_depth(bare_room):
    # The room's +x wall is the plane x = 9 / 2 = 4.5. A camera at (1.0, 2.0, 1.5) looking along
    # +x sees it 3.5 m ahead; nothing else stands at |y| = 2 (the table is within |y| < 1).
    view = bare_room.render(one_pose((1.0, 2.0, 1.5), 0.0, 0.0), ON_AXIS)
    assert view.depth[CENTRE] == pytest.approx(3.5, abs=1e-5)
    assert view.distance[CENTRE] == pytest.approx(3.5, abs=1e-5)
    assert bare_room.surface_names[view.surface[CENTRE]] == "wall +x"
    # Turned 20 degrees to the left, the axis meets the same wall after 3.5 / cos 20 = 3.7246 m.
    turned = bare_room.render(one_pose((1.0, 2.0, 1.5), 20.0, 0.0), ON_AXIS)
    assert turned.depth[CENTRE] == pytest.approx(3.5 / np.cos(np.radians(20.0)), abs=1e-5)


def test_camera_above_the_table_sees_its_top_at_the_hand_computed_depth(bare_room):
    # The table (the preset's only block here) is 0.75 m high. Straight above its centre at
    # height 1.6, looking down, the axis meets the top 1.6 - 0.75 = 0.85 m away.
    boxes = bare_room.geometry.boxes
    table = boxes.names.index("table")
    assert 2 * boxes.half_sizes[table, 2] == pytest.approx(0.75)
    x, y = boxes.centres[table, :2]
    view = bare_room.render(one_pose((x, y, 1.6), 0.0, -90.0), ON_AXIS)
    assert view.depth[CENTRE] == pytest.approx(0.85, abs=1e-5)
    assert bare_room.surface_names[view.surface[CENTRE]].startswith("table")


def test_ray_pointing_down_meets_the_ground_at_h_over_cos(outdoor):
    # From height h = 1.6 m, the axis pitched 60 degrees down makes 30 degrees with the vertical
    # and meets the ground after h / cos 30 = 1.6 / 0.86603 = 1.84752 m, 0.92 m ahead of the
    # camera (props keep 1.5 m clear of the path, so nothing is in between).
    x, y, h = outdoor.train_poses[7, :3, 3]
    assert h == pytest.approx(1.6)
    view = outdoor.render(one_pose((x, y, h), 33.0, -60.0), ON_AXIS)
    assert view.distance[CENTRE] == pytest.approx(1.6 / np.cos(np.radians(30.0)), abs=1e-5)
    assert outdoor.surface_names[view.surface[CENTRE]] == "ground"


def test_ray_pointing_up_sees_sky(outdoor):
    centre = outdoor.train_poses[0, :3, 3]
    hits = outdoor.cast(centre[None], np.array([[0.0, 0.0, 1.0], [0.3, 0.1, 1.0]]))
    assert np.all(np.isinf(hits.t)) and np.all(hits.box == -1) and not np.any(hits.ground)
    # Pitched 80 degrees up the whole centre of the view is sky: depth inf, surface -1, blue above red.
    view = outdoor.render(one_pose(centre, 10.0, 80.0), ON_AXIS)
    middle = (slice(50, 70), slice(70, 90))
    assert np.all(np.isinf(view.depth[middle])) and np.all(view.surface[middle] == -1)
    assert np.all(view.rgb[middle][..., 2] > view.rgb[middle][..., 0])


def test_depth_is_ray_distance_times_the_cosine_to_the_axis(indoor):
    view = indoor.render(indoor.train_poses[3])
    rays = camera_rays(indoor.train_poses[3], indoor.intrinsics)
    np.testing.assert_allclose(view.depth.ravel(), view.distance.ravel() * rays.depth_scale, rtol=1e-6)
    # Corner pixel: cos = 1 / |(x, y, 1)| with x = (0.5 - cx) / fx, y = (0.5 - cy) / fy.
    k = indoor.intrinsics
    cosine = 1.0 / np.linalg.norm([(0.5 - k.cx) / k.fx, (0.5 - k.cy) / k.fy, 1.0])
    assert view.depth[0, 0] == pytest.approx(view.distance[0, 0] * cosine, rel=1e-6)


# ---- density ------------------------------------------------------------------------------


def test_sigma_is_dense_inside_blocks_and_zero_in_free_space(outdoor):
    boxes = outdoor.geometry.boxes
    b = boxes.names.index("kiosk")
    # 1 cm inside and 1 cm outside the block's +x face, along the block's own x axis.
    axis = np.array([np.cos(boxes.yaws[b]), np.sin(boxes.yaws[b]), 0.0])
    inner = boxes.centres[b] + (boxes.half_sizes[b, 0] - 0.01) * axis
    outer = boxes.centres[b] + (boxes.half_sizes[b, 0] + 0.01) * axis
    below_ground = np.array([0.0, 0.0, -0.01])
    points = np.stack([boxes.centres[b], inner, outer, below_ground, outdoor.train_poses[0, :3, 3]])
    np.testing.assert_array_equal(outdoor.sigma_fn(points), [1e3, 1e3, 0.0, 1e3, 0.0])
    np.testing.assert_array_equal(outdoor.inside_any_block(points), [True, True, False, False, False])
    assert outdoor.signed_distance(outer[None])[0] == pytest.approx(0.01, abs=1e-9)


def test_sigma_is_dense_beyond_the_room_walls_and_takes_torch(bare_room):
    # The room spans |x| < 4.5, |y| < 3.5, 0 < z < 3; the table stands within |y| < 1.
    points = [[4.49, 3.0, 1.0], [4.51, 3.0, 1.0], [0.0, 3.0, 3.01], [0.0, 3.0, -0.01]]
    sigma = bare_room.sigma_fn(torch.tensor(points, dtype=torch.float32))
    assert isinstance(sigma, torch.Tensor) and sigma.dtype == torch.float32 and sigma.shape == (4,)
    np.testing.assert_array_equal(sigma.numpy(), [0.0, 1e3, 1e3, 1e3])
    assert not bare_room.inside_any_block(np.array(points[1]))  # matter, but a wall, not a block


# ---- trajectories -------------------------------------------------------------------------


@pytest.mark.parametrize(("preset", "margin"), [("indoor", 0.4), ("outdoor", 2.0)])
def test_far_test_path_stays_away_from_the_training_path(preset, margin, indoor, outdoor):
    world = make_world("indoor", n_train=120, n_test=40, test_path="far") if preset == "indoor" else outdoor
    assert world.config.test_path == "far"
    dense_train = world.paths.train.poses(4000)[:, :3, 3]  # (4000, 3), spacing <= 1.5 cm indoors
    test = world.test_poses[:, :3, 3]
    gaps = np.linalg.norm(test[:, None] - dense_train[None], axis=-1).min(axis=1)
    assert gaps.min() > margin


@pytest.mark.parametrize("preset", ["indoor", "outdoor"])
def test_cameras_are_valid_upright_clear_of_matter_and_see_no_close_surface(preset, indoor, outdoor):
    world = indoor if preset == "indoor" else outdoor
    for poses in (world.train_poses, world.test_poses):
        check_poses(poses)
        centres = poses[:, :3, 3]
        assert not np.any(world.occupied(centres))
        assert world.signed_distance(centres).min() > 0.3
        assert world.nearest_surface_in_view(poses).min() >= world.config.view_clearance
        assert np.all(poses[:, 2, 1] < -0.5)  # image "down" points down in the world (z up)


def test_heights_outdoor_fixed_indoor_hand_held(indoor, outdoor):
    np.testing.assert_allclose(outdoor.train_poses[:, 2, 3], 1.6)
    np.testing.assert_allclose(outdoor.test_poses[:, 2, 3], 1.6)
    # Training heights 1.3 +- 0.4 m; the near test path adds its own swing of up to 0.6 x 0.4 = 0.24 m.
    assert indoor.train_poses[:, 2, 3].min() >= 0.9 - 1e-9 and indoor.train_poses[:, 2, 3].max() <= 1.7 + 1e-9
    heights = np.concatenate([indoor.train_poses[:, 2, 3], indoor.test_poses[:, 2, 3]])
    assert heights.min() >= 0.66 - 1e-9 and heights.max() <= 1.94 + 1e-9 and np.ptp(heights) > 0.5


def test_training_frames_form_a_smooth_video(indoor):
    poses = indoor.paths.train.poses(300)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=-1)
    turns = rotation_angle_deg(poses[1:, :3, :3], poses[:-1, :3, :3])
    # Loop length about 2 pi sqrt((2.2^2 + 1.6^2) / 2) = 12 m over 300 frames: about 4 cm a step.
    assert steps.max() < 0.1 and steps.max() < 1.5 * steps.min()
    assert turns.max() < 5.0


# ---- rendering ----------------------------------------------------------------------------


def test_render_160x120_takes_under_a_second(outdoor):
    outdoor.render(outdoor.train_poses[0])  # warm up
    start = time.perf_counter()
    view = outdoor.render(outdoor.train_poses[10])
    elapsed = time.perf_counter() - start
    assert view.rgb.shape == (120, 160, 3) and view.rgb.dtype == np.float32
    assert view.rgb.min() >= 0.0 and view.rgb.max() <= 1.0
    assert elapsed < 1.0, f"160x120 render took {elapsed:.3f} s"


def test_any_intrinsics_and_supersampling(indoor):
    pose = indoor.test_poses[5]
    small = Intrinsics(width=41, height=23, fx=30.0, fy=28.0, cx=19.0, cy=12.5)
    view = indoor.render(pose, small)
    assert view.rgb.shape == (23, 41, 3) and view.depth.shape == (23, 41)
    fine = indoor.render(pose, small, supersample=3)
    # The central of the 3 x 3 rays passes through the pixel centre: same depth, similar colour.
    np.testing.assert_array_equal(fine.depth, view.depth)
    assert np.mean(np.abs(fine.rgb - view.rgb)) < 0.05
    with pytest.raises(ValueError, match="supersample"):
        indoor.render(pose, small, supersample=2)
    with pytest.raises(ValueError, match="c2w"):
        indoor.render(np.eye(3), small)


def test_same_seed_same_world_other_seed_other_world():
    a, b = make_world("indoor", seed=4, n_train=6, n_test=2), make_world("indoor", seed=4, n_train=6, n_test=2)
    np.testing.assert_array_equal(a.geometry.boxes.centres, b.geometry.boxes.centres)
    np.testing.assert_array_equal(a.train_poses, b.train_poses)
    np.testing.assert_array_equal(a.render(a.test_poses[1]).rgb, b.render(b.test_poses[1]).rgb)
    c = make_world("indoor", seed=5, n_train=6, n_test=2)
    assert not np.allclose(a.train_poses[:, :3, 3], c.train_poses[:, :3, 3])
    assert c.geometry.boxes.centres.shape != a.geometry.boxes.centres.shape or not np.allclose(
        a.geometry.boxes.centres, c.geometry.boxes.centres
    )


def test_layout_does_not_depend_on_frame_counts():
    a, b = make_world("outdoor", n_train=5, n_test=1), make_world("outdoor", n_train=50, n_test=9)
    np.testing.assert_array_equal(a.geometry.boxes.centres, b.geometry.boxes.centres)


@pytest.mark.parametrize("preset", ["indoor", "outdoor"])
def test_far_apart_views_differ(preset, indoor, outdoor):
    world = indoor if preset == "indoor" else outdoor
    train, test = world.train_poses[0], world.test_poses[len(world.test_poses) // 2]
    assert np.linalg.norm(train[:3, 3] - test[:3, 3]) > 1.0
    images = world.render_images(np.stack([train, test]))
    assert images.shape == (2, 120, 160, 3)
    assert np.mean(np.abs(images[0] - images[1])) > 0.05
    assert images[0].std() > 0.05  # textured, not a flat colour


# ---- configuration, Scene and files -------------------------------------------------------


def test_config_presets_and_errors():
    cfg = toy_world_config("indoor", n_train=7)
    assert cfg.n_train == 7 and cfg.area == (9.0, 7.0) and cfg.room_height == 3.0 and cfg.density == 1e3
    with pytest.raises(ValueError, match="unknown preset 'forest'"):
        toy_world_config("forest")
    with pytest.raises(ValueError, match=r"unknown config field\(s\) \['n_frames'\]"):
        toy_world_config("outdoor", n_frames=3)
    with pytest.raises(ValueError, match="toyworld.supersample"):
        toy_world_config("outdoor", supersample=4)


def test_make_scene_is_a_lazy_metric_scene():
    scene = make_scene("outdoor", n_train=3, n_test=2, width=32, height=24, seed=1)
    assert scene.source_format == "toyworld" and scene.metric_scale == 1.0
    assert scene.image_names == ("train/000000.png", "train/000001.png", "train/000002.png",
                                 "test/000000.png", "test/000001.png")
    assert scene.split == ("train",) * 3 + ("test",) * 2
    assert isinstance(scene.images, ImageFunction)
    world = make_world("outdoor", n_train=3, n_test=2, width=32, height=24, seed=1)
    np.testing.assert_array_equal(scene.image(3), world.render(world.test_poses[0]).rgb)
    np.testing.assert_array_equal(scene.poses[3], world.test_poses[0])


def test_write_scene_then_load_scene_round_trip(tmp_path):
    scene = make_scene("indoor", n_train=3, n_test=2, width=40, height=30)
    path = write_scene(scene, tmp_path / "toy")
    assert path == tmp_path / "toy" / "transforms.json"
    assert (tmp_path / "toy" / "test" / "000001.png").is_file()
    loaded = load_scene(tmp_path / "toy")
    assert loaded.image_names == scene.image_names and loaded.split == scene.split
    assert loaded.metric_scale == 1.0
    np.testing.assert_allclose(loaded.poses, scene.poses, atol=1e-9)
    assert loaded.intrinsics[0].fx == pytest.approx(scene.intrinsics[0].fx)
    # PNGs hold 8 bits: at most half a step (0.5 / 255) from the rendered colour.
    assert np.abs(loaded.image(4) - scene.image(4)).max() <= 0.5 / 255 + 1e-6


@pytest.mark.parametrize("preset", ["indoor", "outdoor"])
def test_test_heading_same_walks_the_training_way_with_its_view_direction(preset):
    different = camera_paths(toy_world_config(preset))
    same = camera_paths(toy_world_config(preset, test_heading="same"))
    # Presets: train anticlockwise, test clockwise; heading offsets 65 / -50 deg indoors, 0 / 35 deg outdoors.
    expected = {"indoor": (np.radians(65.0), np.radians(-50.0)), "outdoor": (0.0, np.radians(35.0))}[preset]
    assert (different.train.clockwise, different.test.clockwise) == (False, True)
    assert (different.train.heading_offset, different.test.heading_offset) == pytest.approx(expected)
    # "same": the test loop keeps its own place and size but walks and looks as the training loop does.
    assert same.test.clockwise is False
    assert same.test.heading_offset == pytest.approx(expected[0])
    assert same.test.radii == different.test.radii and same.test.centre == different.test.centre
    assert same.train.heading_offset == different.train.heading_offset


def test_unknown_test_heading_is_refused_by_name():
    with pytest.raises(ValueError, match="toyworld.test_heading"):
        toy_world_config("indoor", test_heading="sideways")


def nearest_training_statistics(world: ToyWorld) -> tuple[float, float, float]:
    """Median and p90 distance from each test camera to the nearest training camera, median axis angle."""
    train, test = world.train_poses, world.test_poses
    distance = np.linalg.norm(test[:, None, :3, 3] - train[None, :, :3, 3], axis=-1)  # (T, N)
    nearest = distance.argmin(axis=1)
    cosine = np.sum(test[:, :3, 2] * train[nearest, :3, 2], axis=-1)
    angle = np.degrees(np.arccos(np.clip(cosine, -1, 1)))
    return float(np.median(distance.min(axis=1))), float(np.percentile(distance.min(axis=1), 90)), float(
        np.median(angle))


def test_near_test_path_matches_the_redkitchen_geometry_over_seeds():
    # 7-Scenes redkitchen subset (tests/lens/test_lens_coverage.py computes it from the files):
    # median 0.205 m, p90 0.324 m, 12.7 deg. The indoor default ("near", same heading, as the
    # bench's 60 train / 100 test frames) over seeds 0-4 was measured at a mean 0.197 m, 0.327 m and
    # 12.8 deg; each seed stays within a band around those (seed 0: 0.169 m, 0.347 m, 18.6 deg).
    stats = np.array([nearest_training_statistics(make_world("indoor", seed=seed, n_train=60, n_test=100,
                                                             width=16, height=12, test_heading="same"))
                      for seed in range(5)])  # (5, 3)
    mean = stats.mean(axis=0)
    assert mean[0] == pytest.approx(0.205, abs=0.03)
    assert mean[1] == pytest.approx(0.324, abs=0.04)
    assert mean[2] == pytest.approx(12.7, abs=3.0)
    # The far path: every test camera beyond the paper's indoor d_max = 0.5 m from the training ones.
    far = make_world("indoor", seed=0, n_train=60, n_test=100, width=16, height=12, test_path="far")
    assert nearest_training_statistics(far)[0] > 0.5


def test_clutter_stands_in_the_band_around_the_training_path():
    world = make_world("indoor", seed=0, n_train=60, n_test=20, width=16, height=12)
    names = world.geometry.boxes.names
    # 8 asked for; a block that finds no free spot in 50 tries is left out.
    assert world.config.clutter == 8 and names.count("pillar") + names.count("counter") + names.count("stand") >= 6
    # Points 0.45 m outside the training cameras (horizontally) at their heights: within d_max = 0.5 m of a
    # training camera, and some of them inside clutter, which stands 0.3-0.44 m from the path.
    train = world.paths.train.poses(600)[:, :3, 3]  # (600, 3)
    centre = np.asarray(world.paths.train.centre)
    outward = train[:, :2] - centre
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    probes = np.column_stack([train[:, :2] + 0.45 * outward, train[:, 2]])
    assert world.occupied(probes).mean() > 0.02
    without = make_world("indoor", seed=0, n_train=60, n_test=20, width=16, height=12, clutter=0)
    assert not np.any(without.occupied(probes))
    # Cameras stay clear: 0.3 m from matter, nothing in view nearer than the least gap.
    assert world.signed_distance(world.train_poses[:, :3, 3]).min() >= 0.3
    with pytest.raises(ValueError, match="toyworld.clutter_gap"):
        toy_world_config("indoor", clutter_gap=(0.1, 0.3))
    with pytest.raises(ValueError, match="toyworld.test_path"):
        toy_world_config("indoor", test_path="sideways")


def test_outdoor_clutter_includes_facades_and_keeps_the_old_far_test_path():
    world = make_world("outdoor", seed=0, n_train=40, n_test=10, width=16, height=12)
    assert world.config.test_path == "far"
    assert "facade" in world.geometry.boxes.names
