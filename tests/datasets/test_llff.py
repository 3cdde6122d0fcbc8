"""LLFF poses_bounds.npy scenes on small hand-written fixtures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lens_core.cameras import Intrinsics
from lens_core.datasets import SceneFormatError, detect_format, llff, load_scene

# LLFF rotation columns are [down, right, backwards] in world coordinates.
# Frame 0: OpenCV identity (right = x, down = y, forward = z) -> down = (0,1,0), right = (1,0,0), back = (0,0,-1).
DRB_IDENTITY = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
# Frame 1: down = (0,0,-1) (world z is up), right = (1,0,0), back = down x right = (0,-1,0):
# OpenCV x = right = (1,0,0), y = down = (0,0,-1), z = forward = -back = (0,1,0), looking along world +y.
DRB_LOOK_Y = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, -1.0], [-1.0, 0.0, 0.0]])
HWF = (6.0, 8.0, 10.0)  # h, w, focal of the images COLMAP saw (twice the 4x3 files)


def row(rotation_drb: np.ndarray, centre, hwf=HWF, near: float = 0.5, far: float = 4.0) -> np.ndarray:
    matrix = np.concatenate([rotation_drb, np.reshape(centre, (3, 1)), np.reshape(hwf, (3, 1))], axis=1)  # (3, 5)
    return np.concatenate([matrix.ravel(), [near, far]])  # (17,)


def make_scene(root: Path, count: int = 9) -> Path:
    (root / "images").mkdir(parents=True)
    rows = [row(DRB_IDENTITY, (1.0, 2.0, 3.0)), row(DRB_LOOK_Y, (0.0, -4.0, 1.5))]
    rows += [row(DRB_IDENTITY, (float(i), 0.0, 0.0)) for i in range(2, count)]
    np.save(root / "poses_bounds.npy", np.stack(rows))
    for i in range(count):
        Image.new("RGB", (4, 3), (10 * i, 0, 0)).save(root / "images" / f"img_{i:02d}.png")
    return root


def test_poses_focal_scale_and_split(tmp_path: Path) -> None:
    scene = llff.read(make_scene(tmp_path / "fern"))
    assert scene.source_format == "llff" and scene.name == "fern" and len(scene) == 9
    assert scene.image_names[:2] == ("images/img_00.png", "images/img_01.png")
    np.testing.assert_allclose(scene.poses[0], [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], atol=0)
    # Frame 1 columns [right, down, forward] = [(1,0,0), (0,0,-1), (0,1,0)], centre (0, -4, 1.5).
    np.testing.assert_allclose(scene.poses[1, :3, :3], [[1, 0, 0], [0, 0, 1], [0, -1, 0]], atol=0)
    np.testing.assert_allclose(scene.poses[1, :3, 3], [0, -4, 1.5], atol=0)
    # NeRF's conversion of the same columns to OpenGL is [right, up, back] = [c1, -c0, c2]; flipping y and z
    # of that gives OpenCV [c1, c0, -c2].
    gl = np.stack([DRB_LOOK_Y[:, 1], -DRB_LOOK_Y[:, 0], DRB_LOOK_Y[:, 2]], axis=-1)
    np.testing.assert_allclose(gl @ np.diag([1.0, -1.0, -1.0]), scene.poses[1, :3, :3], atol=0)
    # hwf = (6, 8, 10) with 4x3 image files: fx = 10 * 4 / 8 = 5, fy = 10 * 3 / 6 = 5; centre (2, 1.5).
    assert scene.intrinsics[0] == Intrinsics(4, 3, 5.0, 5.0, 2.0, 1.5)
    # llffhold=8: frames 0 and 8 are test.
    assert scene.split == ("test",) + ("train",) * 7 + ("test",)
    assert scene.metric_scale is None
    assert scene.image(3)[0, 0, 0] == pytest.approx(30 / 255)


def test_opencv_to_llff_inverts_llff_to_opencv() -> None:
    np.testing.assert_array_equal(llff.opencv_to_llff(llff.llff_to_opencv(DRB_LOOK_Y)), DRB_LOOK_Y)


def test_read_accepts_the_npy_path_and_image_folder(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", count=2)
    (root / "images_2").mkdir()
    for i in range(2):
        Image.new("RGB", (2, 1)).save(root / "images_2" / f"img_{i:02d}.JPG")
    scene = llff.read(root / "poses_bounds.npy", image_folder="images_2")
    assert scene.image_names == ("images_2/img_00.JPG", "images_2/img_01.JPG")
    # 2x1 files: fx = 10 * 2 / 8 = 2.5, fy = 10 * 1 / 6 = 5/3, cx = 1, cy = 0.5.
    camera = scene.intrinsics[0]
    np.testing.assert_allclose([camera.fx, camera.fy, camera.cx, camera.cy], [2.5, 10 / 6, 1.0, 0.5], rtol=1e-12)


def test_load_scene_detects_llff_over_its_colmap_model(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", count=2)
    (root / "sparse" / "0").mkdir(parents=True)
    for name in ("cameras.bin", "images.bin"):
        (root / "sparse" / "0" / name).write_bytes(b"")
    assert llff.detect(root) and llff.detect(root / "poses_bounds.npy")
    assert detect_format(root) == "llff"
    assert load_scene(root).source_format == "llff"


# --------------------------------------------------------------- malformed input


def test_wrong_shape(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", count=2)
    np.save(root / "poses_bounds.npy", np.zeros((2, 15)))
    with pytest.raises(SceneFormatError) as info:
        llff.read(root)
    assert info.value.path == str(root / "poses_bounds.npy")
    assert "expected shape (N, 17)" in info.value.problem and "(2, 15)" in info.value.problem


def test_pickled_array_is_refused(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", count=2)
    np.save(root / "poses_bounds.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(SceneFormatError) as info:
        llff.read(root)
    assert info.value.path == str(root / "poses_bounds.npy") and "not a plain numeric .npy" in info.value.problem


def test_image_count_mismatch_names_the_folder(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", count=3)
    (root / "images" / "img_02.png").unlink()
    with pytest.raises(SceneFormatError) as info:
        llff.read(root)
    assert info.value.path == str(root / "images")
    assert "has 2 image files" in info.value.problem and "3 rows" in info.value.problem


def test_bad_rotation_and_nan_name_the_row(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", count=3)
    rows = np.load(root / "poses_bounds.npy")
    rows[1, 0] = 0.5  # R[0, 0] of frame 1: no longer orthonormal
    np.save(root / "poses_bounds.npy", rows)
    with pytest.raises(SceneFormatError) as info:
        llff.read(root)
    assert "row 2 (img_01.png)" in info.value.problem and "orthonormal" in info.value.problem
    rows[1, 0] = 0.0
    rows[2, 16] = np.nan
    np.save(root / "poses_bounds.npy", rows)
    with pytest.raises(SceneFormatError, match=r"row 3: NaN"):
        llff.read(root)


def test_bounds_must_be_ordered(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", count=2)
    rows = np.load(root / "poses_bounds.npy")
    rows[0, 15:] = [4.0, 1.0]
    np.save(root / "poses_bounds.npy", rows)
    with pytest.raises(SceneFormatError, match=r"row 1 \(img_00.png\): bounds must satisfy 0 <= near < far"):
        llff.read(root)
