"""tiny-NeRF `.npz` reader: split rule, axes conversion, safe loading, the real tiny-lego file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lens_core.datasets import SceneFormatError, detect_format, load_scene
from lens_core.datasets.tiny_nerf import detect, read


def gl_poses(n: int) -> np.ndarray:
    """(n, 4, 4) OpenGL cameras with world-aligned axes at (0, 0, 4 + i): each looks down -z at the origin."""
    poses = np.tile(np.eye(4, dtype=np.float32), (n, 1, 1))
    poses[:, 2, 3] = 4 + np.arange(n)
    return poses


def write_npz(path: Path, n: int = 12, **overrides: np.ndarray) -> Path:
    arrays = {
        "images": np.linspace(0, 1, n * 3 * 4 * 3, dtype=np.float32).reshape(n, 3, 4, 3),  # (N, H=3, W=4, 3)
        "poses": gl_poses(n),
        "focal": np.float64(5.0),
    }
    arrays.update(overrides)
    np.savez(path, **arrays)
    return path


def test_reads_small_file(tmp_path: Path) -> None:
    path = write_npz(tmp_path / "tiny.npz")
    scene = read(path)
    assert len(scene) == 12 and scene.source_format == "tiny_nerf" and scene.metric_scale is None
    # Default rule: the last min(6, 12 // 10) = 1 frame is test.
    assert scene.split == ("train",) * 11 + ("test",)
    assert scene.image_names[0] == "frame_00000" and scene.image_names[11] == "frame_00011"
    camera = scene.intrinsics[0]
    assert (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy) == (4, 3, 5.0, 5.0, 2.0, 1.5)
    # OpenGL identity axes at (0, 0, 4) -> OpenCV diag(1, -1, -1): forward (z) is world -z, down (y) is world -y.
    np.testing.assert_array_equal(scene.poses[0], [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 4], [0, 0, 0, 1]])
    assert scene.poses.dtype == np.float64
    first = np.linspace(0, 1, 12 * 36, dtype=np.float32)[:36].reshape(3, 4, 3)
    np.testing.assert_array_equal(scene.image(0), first)


def test_split_rule(tmp_path: Path) -> None:
    # 5 frames: 5 // 10 = 0 test frames; 80 frames: min(6, 8) = 6.
    assert read(write_npz(tmp_path / "five.npz", n=5)).split == ("train",) * 5
    assert read(write_npz(tmp_path / "eighty.npz", n=80)).split == ("train",) * 74 + ("test",) * 6
    # Explicit indices win over the rule.
    scene = read(write_npz(tmp_path / "keyed.npz", i_test=np.array([0, 5]), i_val=np.array([3])))
    assert scene.indices("test").tolist() == [0, 5] and scene.indices("val").tolist() == [3]
    assert len(scene.indices("train")) == 9


def test_detect_and_load_scene(tmp_path: Path) -> None:
    path = write_npz(tmp_path / "tiny.npz")
    assert detect(path)
    assert detect_format(path) == "tiny_nerf"
    assert len(load_scene(path)) == 12
    np.savez(tmp_path / "other.npz", images=np.zeros((1, 2, 2, 3)))  # lacks poses and focal
    (tmp_path / "fake.npz").write_bytes(b"not a zip")
    assert not detect(tmp_path / "other.npz")
    assert not detect(tmp_path / "fake.npz")
    assert not detect(tmp_path)


@pytest.mark.parametrize(
    ("overrides", "problem"),
    [
        ({"poses": gl_poses(11)}, "poses: expected shape (12, 4, 4) for 12 images, got (11, 4, 4)"),
        ({"images": np.zeros((12, 3, 4), dtype=np.float32)}, "images: expected shape (N, H, W, 3)"),
        ({"focal": np.array([5.0, 6.0])}, "focal: expected one number, got shape (2,)"),
        ({"focal": np.float64(-1.0)}, "focal: expected a positive number, got -1.0"),
        ({"i_test": np.array([12])}, "i_test: frame index 12 out of range for 12 frames"),
        ({"i_test": np.array([2]), "i_val": np.array([2])}, "i_test: frame 2 is already in split 'val'"),
        ({"focal": np.array([object()], dtype=object)}, "Object arrays cannot be loaded when allow_pickle=False"),
    ],
)
def test_malformed_file_names_file_and_problem(tmp_path: Path, overrides: dict, problem: str) -> None:
    path = write_npz(tmp_path / "bad.npz", **overrides)
    with pytest.raises(SceneFormatError) as info:
        read(path)
    assert info.value.path == str(path)
    assert problem in info.value.problem


def test_bad_poses_name_the_frame(tmp_path: Path) -> None:
    poses = gl_poses(12)
    poses[7, 0, 3] = np.nan
    with pytest.raises(SceneFormatError, match=r"bad.npz: poses\[7\]: NaN or infinite value in pose"):
        read(write_npz(tmp_path / "bad.npz", poses=poses))
    poses = gl_poses(12)
    poses[4, :3, :3] *= 2
    with pytest.raises(SceneFormatError, match=r"poses\[4\]: rotation part is not orthonormal"):
        read(write_npz(tmp_path / "bad.npz", poses=poses))


def test_missing_key_and_unreadable_file(tmp_path: Path) -> None:
    path = tmp_path / "nofocal.npz"
    np.savez(path, images=np.zeros((2, 3, 4, 3), dtype=np.float32), poses=gl_poses(2))
    with pytest.raises(SceneFormatError, match=r"nofocal.npz: missing key\(s\) \['focal'\]"):
        read(path)
    fake = tmp_path / "fake.npz"
    fake.write_bytes(b"not a zip")
    with pytest.raises(SceneFormatError) as info:
        read(fake)
    assert str(info.value) == f"{fake}: not an .npz archive (not a zip file)"
    with pytest.raises(SceneFormatError, match="file missing"):
        read(tmp_path / "absent.npz")


def test_real_tiny_lego(shared_data: Path) -> None:
    path = shared_data / "tiny-lego" / "tiny_nerf_data.npz"
    scene = load_scene(path)
    assert scene.source_format == "tiny_nerf"
    # README: 106 views of 100x100, focal 138.889, first 100 train, last 6 test.
    assert len(scene) == 106
    assert scene.split == ("train",) * 100 + ("test",) * 6
    assert {(k.width, k.height) for k in scene.intrinsics} == {(100, 100)}
    assert scene.intrinsics[0].fx == pytest.approx(138.889, abs=1e-3)
    with np.load(path, allow_pickle=False) as npz:
        raw = npz["poses"].astype(np.float64)
    # OpenCV axes = OpenGL axes with y and z negated; the x axis and the centre are unchanged.
    np.testing.assert_array_equal(scene.poses[:, :3, 0], raw[:, :3, 0])
    np.testing.assert_array_equal(scene.poses[:, :3, 1], -raw[:, :3, 1])
    np.testing.assert_array_equal(scene.poses[:, :3, 2], -raw[:, :3, 2])
    np.testing.assert_array_equal(scene.camera_centres, raw[:, :3, 3])
    # The lego sits at the origin: every OpenCV forward axis (z) points from the camera towards it.
    to_origin = -scene.camera_centres / np.linalg.norm(scene.camera_centres, axis=1, keepdims=True)
    assert np.all(np.sum(scene.poses[:, :3, 2] * to_origin, axis=1) > 0.99)
    assert scene.image(0).shape == (100, 100, 3)
