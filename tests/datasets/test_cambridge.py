"""Cambridge Landmarks reader and writer: hand-computed poses, malformed lines, round trips."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lens_core.cameras import make_pose, quaternion_to_matrix
from lens_core.datasets import SceneFormatError, detect_format, load_scene
from lens_core.datasets.cambridge import detect, read, write_cambridge, write_cambridge_txt

HEADER = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
S = math.sqrt(0.5)
TRAIN_LINES = [
    # q = (cos 45, 0, 0, sin 45): world-to-camera = 90 degrees about z = [[0, -1, 0], [1, 0, 0], [0, 0, 1]],
    # so camera-to-world R = its transpose [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], centre (1, 2, 3).
    f"seq1/frame00001.png 1.0 2.0 3.0 {S!r} 0.0 0.0 {S!r}",
    # q = (0, 1, 0, 0): 180 degrees about x, R = diag(1, -1, -1) both ways; centre (-4.5, 0.25, 10).
    "seq1/frame00002.png -4.5 0.25 10 0 1 0 0",
]
# q = (2, 0, 0, 0) is not unit: normalised to the identity.
TEST_LINES = ["seq2/frame00001.png 0 0 0 2 0 0 0"]


def write_png(path: Path, width: int = 16, height: int = 9) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (width, height), (10, 20, 30)).save(path)


def write_images(root: Path, lines: list[str]) -> None:
    for line in lines:
        write_png(root / line.split()[0])


@pytest.fixture()
def scene_dir(tmp_path: Path) -> Path:
    root = tmp_path / "ShopFacade"
    root.mkdir()
    (root / "dataset_train.txt").write_text(HEADER + "\n".join(TRAIN_LINES) + "\n")
    (root / "dataset_test.txt").write_text(HEADER + "\n".join(TEST_LINES) + "\n\n")  # trailing blank line
    write_images(root, TRAIN_LINES + TEST_LINES)
    return root


def test_reads_hand_computed_poses(scene_dir: Path) -> None:
    scene = read(scene_dir)
    assert scene.image_names == ("seq1/frame00001.png", "seq1/frame00002.png", "seq2/frame00001.png")
    assert scene.split == ("train", "train", "test")
    assert scene.source_format == "cambridge" and scene.metric_scale == 1.0
    np.testing.assert_allclose(scene.poses[0], make_pose([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], [1, 2, 3]), atol=1e-12)
    np.testing.assert_allclose(scene.poses[1], make_pose(np.diag([1, -1, -1]), [-4.5, 0.25, 10]), atol=1e-12)
    np.testing.assert_allclose(scene.poses[2], np.eye(4), atol=1e-12)
    # The camera's x axis (first column of c2w) is world -y for frame 0: mapped back by the w2c rotation
    # it is camera (1, 0, 0).
    np.testing.assert_allclose(quaternion_to_matrix([S, 0, 0, S]) @ scene.poses[0, :3, 0], [1, 0, 0], atol=1e-12)
    assert scene.image(0).shape == (9, 16, 3)


def test_default_intrinsics_follow_posenet_focal(scene_dir: Path) -> None:
    # f = 1670.48 px at 1920 wide; the images are 16 wide: 1670.48 * 16 / 1920 = 13.920666...; centre (8, 4.5).
    camera = read(scene_dir).intrinsics[0]
    assert (camera.width, camera.height) == (16, 9)
    assert camera.fx == pytest.approx(13.9206667) and camera.fy == pytest.approx(13.9206667)
    assert (camera.cx, camera.cy) == (8.0, 4.5)


def test_intrinsics_json_is_rescaled_to_image_size(scene_dir: Path) -> None:
    camera = {"width": 1920, "height": 1080, "fx": 1600, "fy": 1600, "cx": 950, "cy": 530}
    (scene_dir / "intrinsics.json").write_text(json.dumps(camera))
    # Scale 16 / 1920 = 9 / 1080 = 1 / 120: fx = 1600 / 120 = 13.333..., cx = 950 / 120 = 7.91666..., cy = 4.41666...
    k = read(scene_dir).intrinsics[0]
    assert (k.fx, k.fy, k.cx, k.cy) == pytest.approx((1600 / 120, 1600 / 120, 950 / 120, 530 / 120))
    (scene_dir / "intrinsics.json").write_text('{"width": 1920,\n "fx": }')
    with pytest.raises(SceneFormatError, match=r"intrinsics.json:2: invalid JSON"):
        read(scene_dir)
    (scene_dir / "intrinsics.json").write_text('{"width": 1920}')
    with pytest.raises(SceneFormatError, match=r"intrinsics.json: missing key\(s\) \['height', 'fx'"):
        read(scene_dir)


def test_detect_and_load_scene(scene_dir: Path, tmp_path: Path) -> None:
    assert detect(scene_dir)
    assert detect_format(scene_dir) == "cambridge"
    assert len(load_scene(scene_dir)) == 3
    seven = tmp_path / "seven"
    (seven / "seq-01").mkdir(parents=True)
    (seven / "TrainSplit.txt").write_text("sequence1\n")
    assert not detect(seven)
    assert not detect(scene_dir / "dataset_train.txt")


@pytest.mark.parametrize(
    ("line", "problem"),
    [
        ("seq1/frame00003.png 1 2 3 1 0 0", "expected 8 fields (ImageFile X Y Z W P Q R), got 7"),
        ("seq1/frame00003.png 1 2 abc 1 0 0 0", "invalid number 'abc'"),
        ("seq1/frame00003.png 1 2 3 nan 0 0 0", "NaN in pose"),
        ("seq1/frame00003.png inf 2 3 1 0 0 0", "infinite value in pose"),
        ("seq1/frame00003.png 1 2 3 0 0 0 0", "zero quaternion"),
        ("seq1/frame00003.png 1 2 3 1 0 0 0", "image file missing"),
        ("seq1/frame00001.png 1 2 3 1 0 0 0", "image 'seq1/frame00001.png' is listed twice (also dataset_train.txt:4)"),
    ],
)
def test_malformed_line_names_file_line_and_problem(scene_dir: Path, line: str, problem: str) -> None:
    # Header lines 1-3, frames on lines 4 and 5, the bad line on line 6.
    txt = scene_dir / "dataset_train.txt"
    txt.write_text(HEADER + "\n".join([*TRAIN_LINES, line]) + "\n")
    with pytest.raises(SceneFormatError) as info:
        read(scene_dir)
    assert info.value.path == str(txt)
    assert info.value.line == 6
    assert problem in info.value.problem
    assert str(info.value).startswith(f"{txt}:6: ")


def test_missing_header_is_an_error(scene_dir: Path) -> None:
    txt = scene_dir / "dataset_test.txt"
    txt.write_text("\n".join(TEST_LINES) + "\n")
    with pytest.raises(SceneFormatError) as info:
        read(scene_dir)
    assert str(info.value) == f"{txt}:1: expected 3 header lines before the frames, got a frame line"


def test_writer_writes_hand_computed_line(tmp_path: Path) -> None:
    # The inverse of the first TRAIN_LINES entry: c2w R = [[0, 1, 0], [-1, 0, 0], [0, 0, 1]] -> w2c = 90 deg
    # about z -> q = (cos 45, 0, 0, sin 45) = (0.707106781, 0, 0, 0.707106781) at 9 decimals.
    pose = make_pose([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], [1, 2, 3])
    path = write_cambridge_txt(tmp_path / "poses.txt", ["a.png"], pose[None])
    assert path.read_text() == HEADER + (
        "a.png 1.000000000 2.000000000 3.000000000 0.707106781 0.000000000 0.000000000 0.707106781\n"
    )


def test_writer_rejects_bad_input(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="2 image names for 1 poses"):
        write_cambridge_txt(tmp_path / "x.txt", ["a.png", "b.png"], np.eye(4)[None])
    with pytest.raises(ValueError, match=r"image_names\[0\] = 'a b.png' is empty or has whitespace"):
        write_cambridge_txt(tmp_path / "x.txt", ["a b.png"], np.eye(4)[None])
    with pytest.raises(ValueError, match="NaN or infinite"):
        write_cambridge_txt(tmp_path / "x.txt", ["a.png"], np.full((1, 4, 4), np.nan))


def test_round_trip_random_poses(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    n = 20
    quaternions = rng.normal(size=(n, 4))  # uniformly random rotations once normalised
    poses = make_pose(quaternion_to_matrix(quaternions), rng.uniform(-500, 500, size=(n, 3)))
    names = [f"seq{i % 3}/frame{i:05d}.png" for i in range(n)]
    root = tmp_path / "scene"
    root.mkdir()
    write_cambridge_txt(root / "dataset_train.txt", names, poses)
    for name in names:
        write_png(root / name)
    scene = read(root)
    assert scene.image_names == tuple(names)
    # 9 decimals: centres within 5e-10, quaternion components within 5e-10 -> matrix entries within ~2e-9.
    np.testing.assert_allclose(scene.poses, poses, atol=1e-6, rtol=0)


def test_write_cambridge_scene_round_trip(scene_dir: Path, tmp_path: Path) -> None:
    scene = read(scene_dir)
    out = tmp_path / "copy"
    written = write_cambridge(scene, out)
    assert [p.name for p in written] == ["dataset_train.txt", "dataset_test.txt", "intrinsics.json"]
    shutil.copytree(scene_dir / "seq1", out / "seq1")
    shutil.copytree(scene_dir / "seq2", out / "seq2")
    again = read(out)
    assert again.image_names == scene.image_names and again.split == scene.split
    # intrinsics.json holds the default camera (f = 13.920666... at 16x9), read back unchanged.
    assert again.intrinsics[0].to_dict() == pytest.approx(scene.intrinsics[0].to_dict())
    np.testing.assert_allclose(again.poses, scene.poses, atol=1e-6, rtol=0)
