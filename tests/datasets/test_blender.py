"""NeRF-synthetic (Blender) reader: axes conversion, focal, RGBA on white, malformed JSON."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lens_core.cameras import look_at
from lens_core.datasets import SceneFormatError, blender, cambridge, detect_format, load_scene, seven_scenes, tiny_nerf
from lens_core.datasets.blender import detect, read

# tan(angle / 2) = 0.5, so focal = 0.5 * W / 0.5 = W = 4 px for 4x3 images.
ANGLE_X = 2 * math.atan(0.5)
# OpenGL camera at (0, 0, 4), axes = world axes: it looks down -z at the origin.
GL_ABOVE = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 0, 1]]
# OpenGL camera at (4, 0, 0) looking at the origin with world z up: camera -z = (-1, 0, 0), so z = (1, 0, 0),
# y = up = (0, 0, 1), x = y cross z = (0, 1, 0). Columns x, y, z.
GL_SIDE = [[0, 0, 1, 4], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]]


def write_rgba(path: Path) -> None:
    """4x3 RGBA: pixel (0, 0) transparent, pixel (1, 0) opaque red, the rest opaque black."""
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.zeros((3, 4, 4), dtype=np.uint8)
    pixels[..., 3] = 255
    pixels[0, 0] = (0, 255, 0, 0)
    pixels[0, 1] = (255, 0, 0, 255)
    Image.fromarray(pixels, mode="RGBA").save(path)


def write_split(root: Path, split: str, frames: list[dict]) -> None:
    data = {"camera_angle_x": ANGLE_X, "frames": frames}
    (root / f"transforms_{split}.json").write_text(json.dumps(data, indent=2))


@pytest.fixture()
def scene_dir(tmp_path: Path) -> Path:
    root = tmp_path / "lego"
    root.mkdir()
    for name in ("train/r_0.png", "train/r_1.png", "test/r_0.png"):
        write_rgba(root / name)
    write_split(
        root,
        "train",
        [
            {"file_path": "./train/r_0", "transform_matrix": GL_ABOVE},
            {"file_path": "./train/r_1", "transform_matrix": GL_SIDE},
        ],
    )
    write_split(root, "test", [{"file_path": "test/r_0.png", "transform_matrix": GL_ABOVE}])  # extension given
    return root


def test_reads_splits_names_and_focal(scene_dir: Path) -> None:
    scene = read(scene_dir)
    assert scene.image_names == ("train/r_0.png", "train/r_1.png", "test/r_0.png")
    assert scene.split == ("train", "train", "test")
    assert scene.source_format == "blender" and scene.metric_scale is None
    camera = scene.intrinsics[0]
    assert (camera.width, camera.height) == (4, 3)
    assert (camera.fx, camera.fy, camera.cx, camera.cy) == pytest.approx((4.0, 4.0, 2.0, 1.5))


def test_poses_are_converted_to_opencv_axes(scene_dir: Path) -> None:
    scene = read(scene_dir)
    # OpenCV = OpenGL with camera y and z negated: above the origin, the camera's z (forward) is world -z
    # and its y (image down) is world -y.
    np.testing.assert_array_equal(scene.poses[0], [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 4], [0, 0, 0, 1]])
    # The side camera equals look_at from (4, 0, 0) to the origin with z up, which builds OpenCV axes.
    np.testing.assert_allclose(scene.poses[1], look_at([4, 0, 0], [0, 0, 0], up=[0, 0, 1]), atol=1e-12)


def test_rgba_is_composited_on_white(scene_dir: Path) -> None:
    image = read(scene_dir).image(0)
    assert image.shape == (3, 4, 3) and image.dtype == np.float32
    np.testing.assert_array_equal(image[0, 0], [1, 1, 1])  # alpha 0 -> the white background
    np.testing.assert_array_equal(image[0, 1], [1, 0, 0])  # opaque red stays red
    np.testing.assert_array_equal(image[1, 0], [0, 0, 0])


def test_detect_and_load_scene(scene_dir: Path, tmp_path: Path) -> None:
    assert detect(scene_dir)
    assert detect_format(scene_dir) == "blender"
    assert len(load_scene(scene_dir)) == 3
    nerfstudio = tmp_path / "ns"
    nerfstudio.mkdir()
    (nerfstudio / "transforms.json").write_text("{}")
    assert not detect(nerfstudio)
    assert not detect(scene_dir / "transforms_train.json")


def bad_frame_text(second_frame: str) -> str:
    """A hand-laid split file: frame 0 on line 4, the given frame 1 on line 5."""
    return (
        "{\n"
        f'  "camera_angle_x": {ANGLE_X!r},\n'
        '  "frames": [\n'
        '    {"file_path": "./train/r_0", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,4],[0,0,0,1]]},\n'
        f"    {second_frame}\n"
        "  ]\n"
        "}\n"
    )


@pytest.mark.parametrize(
    ("second_frame", "problem"),
    [
        (
            '{"file_path": "./train/r_1", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,4]]}',
            "frames[1].transform_matrix: expected 4x4 matrix, got shape (3, 4)",
        ),
        (
            '{"file_path": "./train/r_1", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,NaN],[0,0,0,1]]}',
            "frames[1].transform_matrix: NaN or infinite value in pose",
        ),
        (
            '{"file_path": "./train/r_1", "transform_matrix": [[2,0,0,0],[0,1,0,0],[0,0,1,4],[0,0,0,1]]}',
            "frames[1].transform_matrix: rotation part is not orthonormal",
        ),
        (
            '{"file_path": "./train/r_1", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,4],[0,0,1,1]]}',
            "frames[1].transform_matrix: last row must be [0, 0, 0, 1]",
        ),
        (
            '{"file_path": "./train/r_9", "transform_matrix": [[1,0,0,0],[0,1,0,0],[0,0,1,4],[0,0,0,1]]}',
            "frames[1].file_path: image file missing",
        ),
    ],
)
def test_malformed_frame_names_file_line_and_problem(scene_dir: Path, second_frame: str, problem: str) -> None:
    path = scene_dir / "transforms_train.json"
    path.write_text(bad_frame_text(second_frame))
    with pytest.raises(SceneFormatError) as info:
        read(scene_dir)
    assert info.value.path == str(path)
    assert info.value.line == 5
    assert problem in info.value.problem


def test_invalid_json_and_missing_fields(scene_dir: Path) -> None:
    path = scene_dir / "transforms_test.json"
    path.write_text('{\n  "camera_angle_x": 0.5,\n  "frames": [\n}\n')  # the list is never closed; '}' on line 4
    with pytest.raises(SceneFormatError, match=r"transforms_test.json:4: invalid JSON"):
        read(scene_dir)
    path.write_text('{"frames": []}')
    with pytest.raises(SceneFormatError, match=r"transforms_test.json: missing 'camera_angle_x'"):
        read(scene_dir)
    path.write_text('{"camera_angle_x": 4.0, "frames": []}')
    with pytest.raises(SceneFormatError, match=r"camera_angle_x: expected radians in \(0, pi\), got 4.0"):
        read(scene_dir)
    path.write_text('{"camera_angle_x": 0.5, "frames": []}')
    with pytest.raises(SceneFormatError, match="'frames': expected a non-empty list"):
        read(scene_dir)


def test_none_of_these_readers_claims_other_layouts(tmp_path: Path) -> None:
    """COLMAP, nerfstudio and LLFF folders, which load_scene hands to the other readers."""
    colmap = tmp_path / "colmap"
    (colmap / "sparse" / "0").mkdir(parents=True)
    for name in ("cameras.txt", "images.txt", "points3D.txt"):
        (colmap / "sparse" / "0" / name).write_text("# empty\n")
    nerfstudio = tmp_path / "nerfstudio"
    nerfstudio.mkdir()
    (nerfstudio / "transforms.json").write_text('{"frames": []}')
    llff = tmp_path / "llff"
    (llff / "images").mkdir(parents=True)
    np.save(llff / "poses_bounds.npy", np.zeros((2, 17)))
    for folder in (colmap, nerfstudio, llff, nerfstudio / "transforms.json", llff / "poses_bounds.npy"):
        for reader in (blender, cambridge, seven_scenes, tiny_nerf):
            assert not reader.detect(folder), (reader.FORMAT, folder)
