"""7-Scenes reader: a hand-made fixture, malformed inputs, and the real redkitchen subset."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lens_core.datasets import SceneFormatError, detect_format, load_scene, seven_scenes

IDENTITY_POSE = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n"
# Rotation by 90 degrees about z (x -> y, y -> -x), centre (1, 2, 3), tab-separated as in 7-Scenes.
ROTZ_POSE = "0\t-1\t0\t1\n1\t0\t0\t2\n0\t0\t1\t3\n0\t0\t0\t1\n"


def write_png(path: Path, width: int = 4, height: int = 3, value: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (width, height), (value, value, value)).save(path)


def write_frame(seq: Path, frame: int, pose_text: str = IDENTITY_POSE, value: int = 0) -> None:
    write_png(seq / f"frame-{frame:06d}.color.png", value=value)
    (seq / f"frame-{frame:06d}.pose.txt").write_text(pose_text)


@pytest.fixture()
def scene_dir(tmp_path: Path) -> Path:
    """Train = sequences 3 and 1 (listed out of order, with blank lines and spaces), test = sequence 2."""
    root = tmp_path / "kitchen"
    root.mkdir()
    (root / "TrainSplit.txt").write_text("sequence3\n\n  sequence1  \n\n")
    (root / "TestSplit.txt").write_text("sequence2\n")
    write_frame(root / "seq-01", 1, ROTZ_POSE, value=255)  # written before frame 0: the reader sorts
    write_frame(root / "seq-01", 0)
    write_frame(root / "seq-03", 0)
    write_frame(root / "seq-02", 0)
    (root / "seq-01" / "frame-000000.depth.png").write_bytes(b"")  # other files are ignored
    return root


def test_reads_frames_in_split_then_sequence_then_frame_order(scene_dir: Path) -> None:
    scene = seven_scenes.read(scene_dir)
    assert scene.image_names == (
        "seq-01/frame-000000.color.png",
        "seq-01/frame-000001.color.png",
        "seq-03/frame-000000.color.png",
        "seq-02/frame-000000.color.png",
    )
    assert scene.split == ("train", "train", "train", "test")
    assert scene.source_format == "7scenes" and scene.metric_scale == 1.0 and scene.name == "kitchen"
    np.testing.assert_array_equal(scene.appearance_ids, [0, 1, 2, 3])
    assert scene.poses.dtype == np.float64
    # ROTZ_POSE is frame 1 of seq-01, i.e. scene frame 1; its centre is (1, 2, 3).
    np.testing.assert_array_equal(scene.poses[1, :3, :3], [[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_array_equal(scene.camera_centres[1], [1, 2, 3])
    np.testing.assert_array_equal(scene.poses[0], np.eye(4))
    # Frame 1 is the white image.
    assert scene.image(1).shape == (3, 4, 3) and scene.image(1).min() == 1.0
    assert scene.image(0).max() == 0.0


def test_colour_intrinsics_scale_to_image_size(scene_dir: Path) -> None:
    # The Kinect RGB camera, 525 px focal at 640x480; images are 4x3: fx = 525 * 4 / 640 = 3.28125,
    # fy = 525 * 3 / 480 = 3.28125, cx = 320 * 4 / 640 = 2, cy = 240 * 3 / 480 = 1.5.
    scene = seven_scenes.read(scene_dir)
    camera = scene.intrinsics[0]
    assert (camera.width, camera.height) == (4, 3)
    assert camera.fx == pytest.approx(3.28125) and camera.fy == pytest.approx(3.28125)
    assert (camera.cx, camera.cy) == (pytest.approx(2.0), pytest.approx(1.5))
    assert scene.depths is None  # only one of the four frames has a depth file


def test_camera_intrinsics_file_is_the_depth_cameras(scene_dir: Path) -> None:
    # tsdf-fusion-python's folders carry camera-intrinsics.txt for their depth frames: it sets the depth
    # camera that registration lifts depth pixels with, and leaves the colour camera at 525 px.
    (scene_dir / "camera-intrinsics.txt").write_text("5 0 2.1\n0 6 1.4\n0 0 1\n")
    for seq, frame in (("seq-01", 0), ("seq-01", 1), ("seq-02", 0), ("seq-03", 0)):
        Image.fromarray(np.full((3, 4), 1000, np.uint16)).save(scene_dir / seq / f"frame-{frame:06d}.depth.png")
    scene = seven_scenes.read(scene_dir)
    depth_camera = scene.depths.registration.depth_camera
    assert (depth_camera.fx, depth_camera.fy, depth_camera.cx, depth_camera.cy) == (5.0, 6.0, 2.1, 1.4)
    assert scene.intrinsics[0].fx == pytest.approx(3.28125)


def test_detect_and_load_scene(scene_dir: Path, tmp_path: Path) -> None:
    assert seven_scenes.detect(scene_dir)
    assert detect_format(scene_dir) == "7scenes"
    assert len(load_scene(scene_dir)) == 4
    # Not a 7-Scenes folder: a split file without sequences, sequences without split files, a file.
    (tmp_path / "only_split").mkdir()
    (tmp_path / "only_split" / "TrainSplit.txt").write_text("sequence1\n")
    (tmp_path / "only_seq" / "seq-01").mkdir(parents=True)
    assert not seven_scenes.detect(tmp_path / "only_split")
    assert not seven_scenes.detect(tmp_path / "only_seq")
    assert not seven_scenes.detect(scene_dir / "TrainSplit.txt")


@pytest.mark.parametrize(
    ("pose_text", "line", "problem"),
    [
        # Line 2 has 3 values.
        ("1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n", 2, "expected 4x4 matrix, got 3 values in row 2"),
        # Blank lines are skipped, so 'abc' sits on file line 3 (row 2).
        ("1 0 0 0\n\n0 abc 0 0\n0 0 1 0\n0 0 0 1\n", 3, "invalid number 'abc' in pose"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n", 3, "NaN in pose"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 -inf\n0 0 0 1\n", 3, "infinite value in pose"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 2\n", 4, "last row of pose must be 0 0 0 1"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n1 1 1 1\n", 5, "expected 4x4 matrix, got more than 4 rows"),
        # A scale of 2 is not a rotation; reported at the first row.
        ("2 0 0 0\n0 2 0 0\n0 0 2 0\n0 0 0 1\n", 1, "rotation part of pose is not orthonormal"),
    ],
)
def test_malformed_pose_names_file_line_and_problem(scene_dir: Path, pose_text: str, line: int, problem: str) -> None:
    pose_path = scene_dir / "seq-03" / "frame-000000.pose.txt"
    pose_path.write_text(pose_text)
    with pytest.raises(SceneFormatError) as info:
        seven_scenes.read(scene_dir)
    assert info.value.path == str(pose_path)
    assert info.value.line == line
    assert problem in info.value.problem
    assert str(info.value).startswith(f"{pose_path}:{line}: ")


def test_short_pose_file_names_file(scene_dir: Path) -> None:
    pose_path = scene_dir / "seq-02" / "frame-000000.pose.txt"
    pose_path.write_text("1 0 0 0\n0 1 0 0\n")
    with pytest.raises(SceneFormatError, match="expected 4x4 matrix, got 2 rows") as info:
        seven_scenes.read(scene_dir)
    assert info.value.path == str(pose_path)


def test_unknown_sequence_names_split_file_and_line(scene_dir: Path) -> None:
    (scene_dir / "TestSplit.txt").write_text("sequence2\n\nsequence9\n")
    with pytest.raises(SceneFormatError) as info:
        seven_scenes.read(scene_dir)
    assert str(info.value) == f"{scene_dir / 'TestSplit.txt'}:3: unknown sequence 'sequence9': folder seq-09 missing"


def test_bad_and_duplicate_split_lines(scene_dir: Path) -> None:
    (scene_dir / "TrainSplit.txt").write_text("sequence1\nseq-03\n")
    with pytest.raises(SceneFormatError, match=r"TrainSplit.txt:2: expected 'sequenceN', got 'seq-03'"):
        seven_scenes.read(scene_dir)
    (scene_dir / "TrainSplit.txt").write_text("sequence1\nsequence2\n")  # sequence2 is also the test sequence
    with pytest.raises(SceneFormatError, match=r"TestSplit.txt:1: sequence 'sequence2' is listed twice"):
        seven_scenes.read(scene_dir)


def test_missing_image_or_pose_names_the_missing_file(scene_dir: Path) -> None:
    image = scene_dir / "seq-01" / "frame-000001.color.png"
    image.unlink()
    with pytest.raises(SceneFormatError) as info:
        seven_scenes.read(scene_dir)
    assert str(info.value) == f"{image}: image file missing"
    write_png(image)
    pose = scene_dir / "seq-02" / "frame-000000.pose.txt"
    pose.unlink()
    with pytest.raises(SceneFormatError) as info:
        seven_scenes.read(scene_dir)
    assert str(info.value) == f"{pose}: pose file missing"


def test_bad_intrinsics_file(scene_dir: Path) -> None:
    k_path = scene_dir / "camera-intrinsics.txt"
    k_path.write_text("5 0 2\n0 5 1.5\n")
    with pytest.raises(SceneFormatError, match="expected 3x3 matrix, got 2 rows") as info:
        seven_scenes.read(scene_dir)
    assert info.value.path == str(k_path)
    k_path.write_text("5 0.5 2\n0 5 1.5\n0 0 1\n")
    with pytest.raises(SceneFormatError, match=r"camera-intrinsics.txt:1: skew"):
        seven_scenes.read(scene_dir)


def test_real_redkitchen_subset(shared_data: Path) -> None:
    root = shared_data / "7scenes-redkitchen-subset"
    assert detect_format(root) == "7scenes"
    scene = load_scene(root)
    # README: seq-01 = 144 train frames, seq-02 = 40 test frames, 640x480; fx = fy = 585 is its depth camera
    # (camera-intrinsics.txt), the colour frames' RGB camera has fx = fy = 525.
    assert len(scene) == 184
    assert scene.split == ("train",) * 144 + ("test",) * 40
    assert scene.image_names[0] == "seq-01/frame-000000.color.png"
    assert scene.image_names[144] == "seq-02/frame-000000.color.png"
    assert {(k.width, k.height, k.fx, k.fy, k.cx, k.cy) for k in scene.intrinsics} == {(640, 480, 525, 525, 320, 240)}
    depth_camera = scene.depths.registration.depth_camera
    assert (depth_camera.fx, depth_camera.fy, depth_camera.cx, depth_camera.cy) == (585, 585, 320, 240)
    np.testing.assert_array_equal(scene.poses[0], np.loadtxt(root / "seq-01" / "frame-000000.pose.txt"))
    np.testing.assert_array_equal(scene.poses[-1], np.loadtxt(root / "seq-02" / "frame-000039.pose.txt"))
    assert scene.image(0).shape == (480, 640, 3)
