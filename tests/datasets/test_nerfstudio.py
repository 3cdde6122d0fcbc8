"""nerfstudio / instant-ngp transforms.json: reader, writers and round trips, on small fixtures."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lens_core.cameras import Distortion, Intrinsics, look_at
from lens_core.datasets import Scene, SceneFormatError, detect_format, load_scene, nerfstudio
from lens_core.datasets.images import ImageArray, ImageFiles

FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


def write_png(path: Path, width: int = 4, height: int = 3, value: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (width, height), (value, 0, 0)).save(path)


def gl_pose(translation) -> list[list[float]]:
    """OpenGL camera-to-world with identity rotation: the camera looks down world -z, image up = world +y."""
    pose = np.eye(4)
    pose[:3, 3] = translation
    return pose.tolist()


def nerfstudio_meta() -> dict:
    return {
        "camera_model": "OPENCV",
        "w": 4, "h": 3, "fl_x": 3.0, "fl_y": 3.5, "cx": 2.0, "cy": 1.5,
        "k1": 0.1, "k2": -0.02, "k3": 0.0, "k4": 0.0, "p1": 0.001, "p2": 0.002,
        "applied_transform": [[1, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0]],
        "frames": [
            {"file_path": "images/a.png", "transform_matrix": gl_pose((1.0, 2.0, 3.0))},
            {"file_path": "./images/b.png", "transform_matrix": gl_pose((0.0, 0.0, 0.0)), "fl_x": 5.0, "k1": 0.0},
            {"file_path": "images/c.png", "transform_matrix": gl_pose((-1.0, 0.0, 0.0))},
        ],
    }  # fmt: skip


def make_scene(root: Path, meta: dict | None = None) -> Path:
    for i, name in enumerate(("a", "b", "c")):
        write_png(root / "images" / f"{name}.png", value=50 * i)
    (root / "transforms.json").write_text(json.dumps(meta or nerfstudio_meta(), indent=2))
    return root


def test_nerfstudio_poses_intrinsics_overrides(tmp_path: Path) -> None:
    scene = nerfstudio.read(make_scene(tmp_path / "poster"))
    assert scene.source_format == "nerfstudio" and scene.name == "poster"
    assert scene.image_names == ("images/a.png", "images/b.png", "images/c.png")
    # OpenGL identity -> OpenCV: camera x stays world x, camera y (down) = world -y, z (forward) = world -z.
    np.testing.assert_array_equal(scene.poses[0], [[1, 0, 0, 1], [0, -1, 0, 2], [0, 0, -1, 3], [0, 0, 0, 1]])
    assert scene.poses.dtype == np.float64
    distortion = Distortion(k1=0.1, k2=-0.02, p1=0.001, p2=0.002)
    assert scene.intrinsics[0] == Intrinsics(4, 3, 3.0, 3.5, 2.0, 1.5, distortion)
    # Frame b overrides fl_x and k1; everything else comes from the top level.
    assert scene.intrinsics[1] == Intrinsics(4, 3, 5.0, 3.5, 2.0, 1.5, Distortion(k2=-0.02, p1=0.001, p2=0.002))
    assert scene.split == ("train",) * 3
    assert scene.appearance_ids.tolist() == [0, 1, 2] and scene.metric_scale is None
    assert scene.image(2)[0, 0, 0] == pytest.approx(100 / 255)


def test_instant_ngp_camera_angle_and_implied_suffix(tmp_path: Path) -> None:
    root = tmp_path / "lego"
    write_png(root / "train" / "r_0.png")
    # camera_angle_x = 2 atan(0.5): f = 0.5 * w / tan(0.5 angle) = 0.5 * 4 / 0.5 = 4; no w/h: read from the PNG.
    frame = {"file_path": "./train/r_0", "transform_matrix": gl_pose((0, 0, 4))}
    meta = {"camera_angle_x": 2 * math.atan(0.5), "frames": [frame]}
    (root / "transforms.json").write_text(json.dumps(meta))
    scene = nerfstudio.read(root / "transforms.json")
    assert scene.image_names == ("train/r_0.png",)
    camera = scene.intrinsics[0]
    assert (camera.width, camera.height, camera.cx, camera.cy) == (4, 3, 2.0, 1.5)
    assert camera.fx == pytest.approx(4.0, rel=1e-12) and camera.fy == pytest.approx(4.0, rel=1e-12)


def test_camera_angle_y_sets_fl_y(tmp_path: Path) -> None:
    root = tmp_path / "scene"
    write_png(root / "a.png")
    # camera_angle_y = 2 atan(0.25) with h = 3: fl_y = 0.5 * 3 / 0.25 = 6; fl_x given as 4.
    frame = {"file_path": "a.png", "transform_matrix": gl_pose((0, 0, 0)), "fl_x": 4.0}
    frame["camera_angle_y"] = 2 * math.atan(0.25)
    (root / "transforms.json").write_text(json.dumps({"frames": [frame]}))
    camera = nerfstudio.read(root).intrinsics[0]
    assert camera.fx == 4.0 and camera.fy == pytest.approx(6.0, rel=1e-12)


def test_split_lists(tmp_path: Path) -> None:
    meta = nerfstudio_meta()
    meta["train_filenames"], meta["val_filenames"] = ["images/a.png"], ["images/b.png"]
    meta["test_filenames"] = ["./images/c.png"]
    scene = nerfstudio.read(make_scene(tmp_path / "scene", meta))
    assert scene.split == ("train", "val", "test")


def test_load_scene_detects_nerfstudio(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene")
    assert nerfstudio.detect(root) and nerfstudio.detect(root / "transforms.json")
    assert detect_format(root) == "nerfstudio"
    assert len(load_scene(root)) == 3 and load_scene(root / "transforms.json").source_format == "nerfstudio"


# ------------------------------------------------------------------- writers


def distinct_scene(root: Path) -> Scene:
    """Three frames with different intrinsics, distortion on two, all three splits, ids and a metric scale."""
    names = ("images/a.png", "images/b.png", "images/c.png")
    for i, name in enumerate(names):
        write_png(root / name, value=60 * i)
    poses = np.stack([look_at((1.0, 2.0, 3.0), (0.0, 0.0, 0.0)), look_at((-2.0, 0.5, 1.0), (0.0, 1.0, 0.0)), np.eye(4)])
    intrinsics = (
        Intrinsics(4, 3, 3.1, 3.2, 2.05, 1.45, Distortion(0.1, -0.02, 0.001, 0.002, 0.003)),
        Intrinsics(4, 3, 5.0, 5.0, 2.0, 1.5),
        Intrinsics(4, 3, 3.1, 3.2, 2.05, 1.45, Distortion(k1=-0.3)),
    )
    return Scene(
        name="scene",
        poses=poses,
        intrinsics=intrinsics,
        split=("train", "val", "test"),
        images=ImageFiles([root / name for name in names]),
        image_names=names,
        appearance_ids=np.array([3, 7, 12]),
        metric_scale=0.25,
        root=root,
    )


def assert_same_scene(a: Scene, b: Scene) -> None:
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-6, rtol=0)
    assert a.intrinsics == b.intrinsics
    assert a.split == b.split
    assert a.image_names == b.image_names
    assert a.appearance_ids.tolist() == b.appearance_ids.tolist()
    assert a.metric_scale == b.metric_scale


def test_write_read_round_trip_per_frame_intrinsics(tmp_path: Path) -> None:
    scene = distinct_scene(tmp_path / "scene")
    path = nerfstudio.write_nerfstudio(scene, tmp_path / "scene")
    assert path == tmp_path / "scene" / "transforms.json"
    meta = json.loads(path.read_text())
    # Intrinsics differ, so every frame carries its own; the split lists name the frames.
    assert "fl_x" not in meta and meta["frames"][1]["fl_x"] == 5.0 and meta["frames"][2]["k1"] == -0.3
    assert (meta["train_filenames"], meta["val_filenames"], meta["test_filenames"]) == (
        ["images/a.png"], ["images/b.png"], ["images/c.png"]
    )  # fmt: skip
    assert meta["metric_scale"] == 0.25 and [f["appearance_id"] for f in meta["frames"]] == [3, 7, 12]
    assert_same_scene(scene, nerfstudio.read(path))


def test_write_read_round_trip_shared_intrinsics_elsewhere(tmp_path: Path) -> None:
    scene = distinct_scene(tmp_path / "scene")
    shared = scene.intrinsics[0]
    scene = Scene(
        name=scene.name, poses=scene.poses, intrinsics=(shared,) * 3, split=scene.split, images=scene.images,
        image_names=scene.image_names, appearance_ids=scene.appearance_ids, metric_scale=None, root=scene.root,
    )  # fmt: skip
    path = nerfstudio.write_nerfstudio(scene, tmp_path / "out" / "views.json")
    meta = json.loads(path.read_text())
    assert meta["fl_x"] == 3.1 and meta["k3"] == 0.003 and "fl_x" not in meta["frames"][0]
    assert "metric_scale" not in meta
    # Images are referenced where they are, relative to the JSON's folder.
    assert meta["frames"][0]["file_path"] == "../scene/images/a.png"
    back = nerfstudio.read(path)
    np.testing.assert_allclose(back.poses, scene.poses, atol=1e-6, rtol=0)
    assert back.intrinsics == scene.intrinsics and back.split == scene.split
    np.testing.assert_array_equal(back.image(1), scene.image(1))


def test_write_nerfstudio_copies_files_and_saves_arrays(tmp_path: Path) -> None:
    scene = distinct_scene(tmp_path / "scene")
    path = nerfstudio.write_nerfstudio(scene, tmp_path / "copy", copy_images=True, show_progress=False)
    copied = nerfstudio.read(path)
    assert copied.image_names == scene.image_names
    assert (tmp_path / "copy" / "images" / "b.png").read_bytes() == (scene.root / "images" / "b.png").read_bytes()

    # Values k / 255 survive the float -> uint8 PNG -> float trip exactly.
    pixels = (np.arange(3 * 3 * 4 * 3).reshape(3, 3, 4, 3) % 256).astype(np.float32) / 255.0  # (N, H, W, 3)
    rendered = Scene(
        name="views", poses=scene.poses, intrinsics=scene.intrinsics, split=scene.split,
        images=ImageArray(pixels), image_names=("r_0", "r_1", "sub/r_2"),
    )  # fmt: skip
    back = nerfstudio.read(nerfstudio.write_nerfstudio(rendered, tmp_path / "rendered", show_progress=False))
    assert back.image_names == ("images/r_0.png", "images/r_1.png", "sub/r_2.png")
    np.testing.assert_array_equal(back.image(2), pixels[2])


def test_write_transforms_json_without_images(tmp_path: Path) -> None:
    camera = Intrinsics(640, 480, 500.0, 500.0, 320.0, 240.0)
    # OpenCV camera at (1, 2, 3) looking down world +z: OpenGL c2w = pose @ diag(1, -1, -1, 1).
    pose = np.eye(4)
    pose[:3, 3] = (1.0, 2.0, 3.0)
    path = nerfstudio.write_transforms_json(
        tmp_path / "views" / "transforms.json", ["v0.png", "v1.png"], np.stack([pose, pose]), camera,
        split=["train", "test"], metric_scale=1.0,
    )  # fmt: skip
    meta = json.loads(path.read_text())
    assert meta["frames"][0]["transform_matrix"] == [[1, 0, 0, 1], [0, -1, 0, 2], [0, 0, -1, 3], [0, 0, 0, 1]]
    assert (meta["w"], meta["h"], meta["fl_x"], meta["camera_model"]) == (640, 480, 500.0, "OPENCV")
    assert "k1" not in meta and "appearance_id" not in meta["frames"][0]
    assert meta["test_filenames"] == ["v1.png"] and meta["val_filenames"] == [] and meta["metric_scale"] == 1.0


def test_write_transforms_json_validates(tmp_path: Path) -> None:
    camera = Intrinsics(4, 3, 3.0, 3.0, 2.0, 1.5)
    with pytest.raises(ValueError, match="image_names: 1 entries for 2 poses"):
        nerfstudio.write_transforms_json(tmp_path / "t.json", ["a.png"], np.stack([np.eye(4)] * 2), camera)
    with pytest.raises(ValueError, match="split: unknown value"):
        nerfstudio.write_transforms_json(tmp_path / "t.json", ["a.png"], np.eye(4)[None], camera, split=["holdout"])
    assert not (tmp_path / "t.json").exists()


# --------------------------------------------------------------- malformed input


def test_invalid_json_names_the_line(tmp_path: Path) -> None:
    root = tmp_path / "scene"
    root.mkdir()
    (root / "transforms.json").write_text('{\n  "fl_x": 3.0,\n  "frames": [\n    {"file_path": "a.png",}\n  ]\n}\n')
    with pytest.raises(SceneFormatError) as info:
        nerfstudio.read(root)
    # The trailing comma on line 4 leaves a property name expected there.
    assert info.value.path == str(root / "transforms.json") and info.value.line == 4
    assert "not valid JSON" in info.value.problem


@pytest.mark.parametrize(
    ("change", "field", "problem"),
    [
        ({"transform_matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "frames[1].transform_matrix", "4x4 matrix"),
        ({"transform_matrix": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "frames[1].transform_matrix",
         "orthonormal"),
        ({"camera_model": "OPENCV_FISHEYE"}, "frames[1].camera_model", "'OPENCV_FISHEYE' is not supported"),
        ({"k4": 0.01}, "frames[1].k4", "fourth radial"),
        ({"fl_y": "big"}, "frames[1].fl_y", "expected a finite number, got 'big'"),
        ({"w": 4.5}, "frames[1].w", "positive integer"),
        ({"file_path": "images/missing.png"}, "frames[1].file_path", "missing.png does not exist"),
    ],
)  # fmt: skip
def test_bad_frame_fields_are_named(tmp_path: Path, change: dict, field: str, problem: str) -> None:
    meta = nerfstudio_meta()
    meta["frames"][1].update(change)
    root = make_scene(tmp_path / "scene", meta)
    with pytest.raises(SceneFormatError) as info:
        nerfstudio.read(root)
    assert info.value.path == str(root / "transforms.json")
    assert info.value.problem.startswith(field) and problem in info.value.problem


def test_bad_split_lists(tmp_path: Path) -> None:
    meta = nerfstudio_meta()
    meta.update({"train_filenames": ["images/a.png", "images/b.png"], "test_filenames": ["images/nope.png"]})
    with pytest.raises(SceneFormatError, match=r"test_filenames: 'images/nope.png' is not the file of any frame"):
        nerfstudio.read(make_scene(tmp_path / "one", meta))
    meta["test_filenames"] = []
    with pytest.raises(SceneFormatError, match=r"frames\[2\] \('images/c.png'\) is in none of"):
        nerfstudio.read(make_scene(tmp_path / "two", meta))


def test_missing_focal_and_frames(tmp_path: Path) -> None:
    meta = nerfstudio_meta()
    del meta["fl_x"], meta["fl_y"]
    with pytest.raises(SceneFormatError, match=r"frames\[0\]: no focal length"):
        nerfstudio.read(make_scene(tmp_path / "one", meta))
    with pytest.raises(SceneFormatError, match="frames: expected a non-empty list"):
        nerfstudio.read(make_scene(tmp_path / "two", {"fl_x": 1.0, "frames": []}))


def test_partial_appearance_ids_and_bad_metric_scale(tmp_path: Path) -> None:
    meta = nerfstudio_meta()
    meta["frames"][0]["appearance_id"] = 4
    with pytest.raises(SceneFormatError, match=r"frames\[1\].appearance_id: missing while other frames have one"):
        nerfstudio.read(make_scene(tmp_path / "one", meta))
    meta = nerfstudio_meta()
    meta["metric_scale"] = -1
    with pytest.raises(SceneFormatError, match="metric_scale: expected a positive number"):
        nerfstudio.read(make_scene(tmp_path / "two", meta))
