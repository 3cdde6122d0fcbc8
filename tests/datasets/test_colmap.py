"""COLMAP sparse models, text and binary, on small hand-written fixtures."""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lens_core.cameras import Distortion, Intrinsics
from lens_core.datasets import SceneFormatError, colmap, detect_format, load_scene
from lens_core.datasets.llff import holdout_split

SQRT_HALF = float(np.sqrt(0.5))


@dataclass(frozen=True)
class Camera:
    camera_id: int
    model: str
    width: int
    height: int
    params: tuple[float, ...]


@dataclass(frozen=True)
class Img:
    image_id: int
    qvec: tuple[float, float, float, float]
    tvec: tuple[float, float, float]
    camera_id: int
    name: str
    points: tuple[tuple[float, float, int], ...] = ()


CAMERAS = (
    Camera(1, "PINHOLE", 4, 3, (3.0, 3.5, 2.0, 1.5)),
    Camera(2, "OPENCV", 4, 3, (3.0, 3.0, 2.0, 1.5, 0.1, -0.02, 0.001, 0.002)),
    # Twice the size of the 4x3 images: read back at half scale.
    Camera(3, "SIMPLE_RADIAL", 8, 6, (6.0, 4.0, 3.0, 0.05)),
)
IMAGES = (
    # 90 degrees about z: q = (cos 45, 0, 0, sin 45).
    Img(7, (SQRT_HALF, 0.0, 0.0, SQRT_HALF), (1.0, 2.0, 3.0), 1, "b.png", ((1.0, 2.0, -1), (3.0, 4.0, 5))),
    Img(3, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 2, "a.png"),
    # 180 degrees about x: q = (0, 1, 0, 0).
    Img(12, (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 5.0), 3, "c.png"),
)


def write_png(path: Path, width: int = 4, height: int = 3, value: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (width, height), (value, 255 - value, 7)).save(path)


def write_text_model(folder: Path, cameras=CAMERAS, images=IMAGES) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    lines = ["# Camera list with one line of data per camera:", f"# Number of cameras: {len(cameras)}"]
    lines += [f"{c.camera_id} {c.model} {c.width} {c.height} {' '.join(map(repr, c.params))}" for c in cameras]
    (folder / "cameras.txt").write_text("\n".join(lines) + "\n")
    lines = ["# Image list with two lines of data per image:", f"# Number of images: {len(images)}"]
    for im in images:
        lines.append(f"{im.image_id} {' '.join(map(repr, im.qvec + im.tvec))} {im.camera_id} {im.name}")
        lines.append(" ".join(f"{x!r} {y!r} {pid}" for x, y, pid in im.points))
    (folder / "images.txt").write_text("\n".join(lines) + "\n")


def cameras_bin(cameras=CAMERAS) -> bytes:
    """COLMAP cameras.bin: uint64 count, per camera int32 id, int32 model id, uint64 w, h, double params."""
    data = struct.pack("<Q", len(cameras))
    for c in cameras:
        data += struct.pack("<iiQQ", c.camera_id, colmap.MODEL_IDS[c.model], c.width, c.height)
        data += struct.pack(f"<{len(c.params)}d", *c.params)
    return data


def images_bin(images=IMAGES) -> bytes:
    """COLMAP images.bin: uint64 count, per image int32 id, 7 doubles, int32 camera, name NUL, points."""
    data = struct.pack("<Q", len(images))
    for im in images:
        data += struct.pack("<i7di", im.image_id, *im.qvec, *im.tvec, im.camera_id)
        data += im.name.encode() + b"\x00" + struct.pack("<Q", len(im.points))
        data += b"".join(struct.pack("<ddq", *p) for p in im.points)
    return data


def write_binary_model(folder: Path, cameras=CAMERAS, images=IMAGES) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "cameras.bin").write_bytes(cameras_bin(cameras))
    (folder / "images.bin").write_bytes(images_bin(images))


def make_scene(root: Path, binary: bool = False, model_dir: str = "sparse/0") -> Path:
    for i, name in enumerate(("a.png", "b.png", "c.png")):
        write_png(root / "images" / name, value=40 * i)
    (write_binary_model if binary else write_text_model)(root / model_dir)
    return root


def test_text_model_poses_intrinsics_ids_and_split(tmp_path: Path) -> None:
    scene = colmap.read(make_scene(tmp_path / "garden"))
    assert scene.source_format == "colmap" and scene.name == "garden"
    # Sorted by name: a (id 3), b (id 7), c (id 12).
    assert scene.image_names == ("images/a.png", "images/b.png", "images/c.png")
    assert scene.appearance_ids.tolist() == [3, 7, 12]
    assert scene.poses.dtype == np.float64

    # a: identity world-to-camera, so identity camera-to-world.
    np.testing.assert_allclose(scene.poses[0], np.eye(4), atol=1e-12)
    # b: R_w2c = Rz(90) = [[0,-1,0],[1,0,0],[0,0,1]], t = (1,2,3).
    # c2w rotation R^T = [[0,1,0],[-1,0,0],[0,0,1]]; centre -R^T t = -(2, -1, 3) = (-2, 1, -3).
    np.testing.assert_allclose(scene.poses[1, :3, :3], [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(scene.poses[1, :3, 3], [-2, 1, -3], atol=1e-12)
    # c: R_w2c = Rx(180) = diag(1,-1,-1), t = (0,0,5): centre = -diag(1,-1,-1) (0,0,5) = (0, 0, 5).
    np.testing.assert_allclose(scene.poses[2, :3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    np.testing.assert_allclose(scene.poses[2, :3, 3], [0, 0, 5], atol=1e-12)

    # a uses camera 2 (OPENCV), b camera 1 (PINHOLE), c camera 3 (SIMPLE_RADIAL 8x6 at 4x3 images: half of
    # f=6, cx=4, cy=3 -> 3, 2, 1.5; k unchanged).
    assert scene.intrinsics[0] == Intrinsics(4, 3, 3.0, 3.0, 2.0, 1.5, Distortion(0.1, -0.02, 0.001, 0.002))
    assert scene.intrinsics[1] == Intrinsics(4, 3, 3.0, 3.5, 2.0, 1.5)
    assert scene.intrinsics[2] == Intrinsics(4, 3, 3.0, 3.0, 2.0, 1.5, Distortion(k1=0.05))

    # llffhold=8: frame 0 is test, frames 1 and 2 train.
    assert scene.split == ("test", "train", "train")
    # The camera centre maps to the camera origin: R_w2c c + t = 0 (here for b).
    np.testing.assert_allclose(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]]) @ [-2, 1, -3] + [1, 2, 3], 0, atol=1e-12)
    # Images are lazy files: b.png was written with red = 40.
    assert scene.image(1).shape == (3, 4, 3)
    assert scene.image(1)[0, 0, 0] == pytest.approx(40 / 255)


def test_holdout_split_every_eighth_from_the_first() -> None:
    # Frames 0 and 8 of 10 are test (NeRF's i_test = arange(N)[::8]).
    assert holdout_split(10) == ("test",) + ("train",) * 7 + ("test", "train")


def test_binary_and_text_models_give_identical_scenes(tmp_path: Path) -> None:
    text = colmap.read(make_scene(tmp_path / "text"))
    binary = colmap.read(make_scene(tmp_path / "binary", binary=True))
    np.testing.assert_array_equal(text.poses, binary.poses)
    assert text.intrinsics == binary.intrinsics
    assert text.image_names == binary.image_names
    assert text.split == binary.split
    assert text.appearance_ids.tolist() == binary.appearance_ids.tolist()


@pytest.mark.parametrize("model_dir", ["sparse/0", "sparse"])
def test_layouts_scene_folder_and_model_folder(tmp_path: Path, model_dir: str) -> None:
    root = make_scene(tmp_path / "scene", model_dir=model_dir)
    from_root = colmap.read(root)
    from_model = colmap.read(root / model_dir)
    assert from_root.root == root and from_model.root == root
    assert from_model.image_names == from_root.image_names
    np.testing.assert_array_equal(from_model.poses, from_root.poses)


def test_model_folder_alone_with_images_beside(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "model", model_dir=".")
    scene = colmap.read(root)
    assert scene.root == root and len(scene) == 3


def test_image_folder_override(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene")
    for name in ("a.png", "b.png", "c.png"):
        write_png(root / "images_2" / name, width=2, height=1)
    scene = colmap.read(root, image_folder="images_2")
    assert scene.image_names[0] == "images_2/a.png"
    # Camera 2 (4x3, fx = fy = 3, cx = 2, cy = 1.5) at 2x1: x scale 0.5, y scale 1/3 -> 1.5, 1.0, 1.0, 0.5.
    camera = scene.intrinsics[0]
    assert (camera.width, camera.height) == (2, 1)
    np.testing.assert_allclose([camera.fx, camera.fy, camera.cx, camera.cy], [1.5, 1.0, 1.0, 0.5], rtol=1e-12)
    assert camera.distortion == Distortion(0.1, -0.02, 0.001, 0.002)


def test_load_scene_detects_colmap(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", binary=True)
    assert colmap.detect(root) and colmap.detect(root / "sparse" / "0")
    assert detect_format(root) == "colmap"
    scene = load_scene(root)
    assert scene.source_format == "colmap" and len(scene) == 3


def test_llff_folder_with_its_colmap_model_is_left_to_llff(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene")
    (root / "poses_bounds.npy").write_bytes(b"")
    assert not colmap.detect(root)
    assert len(load_scene(root, format="colmap")) == 3


# --------------------------------------------------------------- malformed input


def test_unsupported_camera_model_text(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene")
    cameras = CAMERAS + (Camera(9, "OPENCV_FISHEYE", 4, 3, (3.0, 3.0, 2.0, 1.5, 0.1, 0.0, 0.0, 0.0)),)
    write_text_model(root / "sparse" / "0", cameras=cameras)
    with pytest.raises(SceneFormatError) as info:
        colmap.read(root)
    # Two comment lines, then cameras 1, 2, 3 on lines 3-5: camera 9 is on line 6.
    assert info.value.path.endswith("cameras.txt") and info.value.line == 6
    assert "camera 9" in info.value.problem and "OPENCV_FISHEYE" in info.value.problem


def test_unsupported_camera_model_binary(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", binary=True)
    cameras = (Camera(4, "FULL_OPENCV", 4, 3, (3.0, 3.0, 2.0, 1.5, 0.1, 0.0, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0)),)
    (root / "sparse" / "0" / "cameras.bin").write_bytes(cameras_bin(cameras))
    with pytest.raises(SceneFormatError) as info:
        colmap.read(root)
    assert info.value.path.endswith("cameras.bin") and info.value.line is None
    assert "camera record 1" in info.value.problem and "camera 4" in info.value.problem
    assert "FULL_OPENCV" in info.value.problem and "k4" in info.value.problem


def test_full_opencv_without_rational_terms_is_read(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", binary=True)
    cameras = (
        Camera(1, "FULL_OPENCV", 4, 3, (3.0, 3.0, 2.0, 1.5, 0.1, 0.2, 0.01, 0.02, 0.3, 0.0, 0.0, 0.0)),
        Camera(2, "RADIAL", 4, 3, (3.0, 2.0, 1.5, 0.1, 0.2)),
        Camera(3, "SIMPLE_PINHOLE", 8, 6, (3.0, 2.0, 1.5)),
    )
    (root / "sparse" / "0" / "cameras.bin").write_bytes(cameras_bin(cameras))
    scene = colmap.read(root)
    # FULL_OPENCV params k1, k2, p1, p2, k3 in positions 4..8.
    assert scene.intrinsics[1].distortion == Distortion(0.1, 0.2, 0.01, 0.02, 0.3)
    assert scene.intrinsics[0].distortion == Distortion(k1=0.1, k2=0.2)
    assert scene.intrinsics[2] == Intrinsics(4, 3, 1.5, 1.5, 1.0, 0.75)  # SIMPLE_PINHOLE at half size (8x6)


def test_bad_number_in_images_txt_names_the_line(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene")
    path = root / "sparse" / "0" / "images.txt"
    lines = path.read_text().splitlines()
    lines[4] = lines[4].replace("0.0", "zero", 1)  # line 5: the header line of the 2nd image (id 3)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneFormatError) as info:
        colmap.read(root)
    assert info.value.path == str(path) and info.value.line == 5
    assert "not a number" in info.value.problem and "zero" in info.value.problem
    assert str(info.value).startswith(f"{path}:5: ")


def test_missing_points_line_is_reported(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene")
    path = root / "sparse" / "0" / "images.txt"
    lines = path.read_text().splitlines()
    del lines[3]  # the points line of image 7; image 3's 10-field header takes its place on line 4
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(SceneFormatError) as info:
        colmap.read(root)
    assert info.value.line == 4
    assert "2D points of image 7" in info.value.problem and "10 values" in info.value.problem


def test_missing_image_file_names_it(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene")
    (root / "images" / "c.png").unlink()
    with pytest.raises(SceneFormatError) as info:
        colmap.read(root)
    # Image 12 (c.png) has its header on line 7: 2 comments + 2 lines each for images 7 and 3.
    assert info.value.path.endswith("images.txt") and info.value.line == 7
    assert str(root / "images" / "c.png") in info.value.problem and "does not exist" in info.value.problem


def test_unknown_camera_reference(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", binary=True)
    images = (Img(5, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 42, "a.png"),)
    (root / "sparse" / "0" / "images.bin").write_bytes(images_bin(images))
    with pytest.raises(SceneFormatError) as info:
        colmap.read(root)
    assert "image record 1 of 1" in info.value.problem and "camera 42 is not in the cameras file" in info.value.problem


def test_truncated_images_bin_names_the_byte_offset(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", binary=True)
    path = root / "sparse" / "0" / "images.bin"
    data = images_bin((Img(5, (1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1, "a.png"),))
    # 8 (count) + 64 (id, 7 doubles, camera id) + 6 ("a.png" NUL) + 8 (point count) = 86 bytes.
    assert len(data) == 86
    path.write_bytes(data[:80])  # cuts the point count, which starts at byte 8 + 64 + 6 = 78
    with pytest.raises(SceneFormatError) as info:
        colmap.read(root)
    assert info.value.path == str(path)
    assert "truncated" in info.value.problem and "image record 1 of 1 (byte 8)" in info.value.problem
    assert "2D point count needs 8 bytes at byte offset 78" in info.value.problem


def test_truncated_cameras_bin_names_the_record(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", binary=True)
    path = root / "sparse" / "0" / "cameras.bin"
    # Records: 8 (count), then camera 1 = 24 + 4 * 8 = 56 bytes, camera 2 starts at byte 64.
    # Camera 2's header (24 bytes) ends at 88; cut inside its 8 OPENCV params.
    path.write_bytes(cameras_bin()[:100])
    with pytest.raises(SceneFormatError) as info:
        colmap.read(root)
    assert "camera record 2 of 3 (byte 64)" in info.value.problem
    assert "8 parameters of OPENCV needs 64 bytes at byte offset 88" in info.value.problem


def test_trailing_bytes_are_reported(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene", binary=True)
    path = root / "sparse" / "0" / "cameras.bin"
    path.write_bytes(cameras_bin() + b"\x00\x01")
    with pytest.raises(SceneFormatError, match="2 unexpected bytes after the last camera record"):
        colmap.read(root)


def test_no_model_and_no_image_folder(tmp_path: Path) -> None:
    (tmp_path / "empty").mkdir()
    with pytest.raises(SceneFormatError, match="no COLMAP model"):
        colmap.read(tmp_path / "empty")
    write_text_model(tmp_path / "bare" / "sparse" / "0")
    with pytest.raises(SceneFormatError) as info:
        colmap.read(tmp_path / "bare")
    assert info.value.path == str(tmp_path / "bare" / "images") and "does not exist" in info.value.problem


def test_zero_quaternion_is_rejected(tmp_path: Path) -> None:
    root = make_scene(tmp_path / "scene")
    images = (Img(5, (0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 1, "a.png"),)
    write_text_model(root / "sparse" / "0", images=images)
    with pytest.raises(SceneFormatError) as info:
        colmap.read(root)
    assert info.value.line == 3 and "image 5: quaternion" in info.value.problem
