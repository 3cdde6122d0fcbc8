"""VisualSFM models and Cambridge Landmarks' `reconstruction.nvm`: hand-written files, hand-computed cameras."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lens_core.datasets import SceneFormatError, load_scene
from lens_core.datasets.nvm import image_key, opencv_distortion, read_nvm_cameras

HEADER = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
S = math.sqrt(0.5)
# The model lists .jpg names where the pose files list .png (as Cambridge Landmarks does), two of three frames.
NVM_TEXT = f"""NVM_V3

2
seq1/frame00001.jpg 1600 {S!r} 0 0 {S!r} 1 2 3 -2e-08 0
seq1/frame00002.jpg 1700.5 1 0 0 0 -4.5 0.25 10 0 0

1
0 0 0 255 255 255 1 0 0 0
"""


def write_png(path: Path, width: int = 16, height: int = 9) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (width, height), (10, 20, 30)).save(path)


@pytest.fixture()
def cambridge(tmp_path: Path) -> Path:
    root = tmp_path / "KingsCollege"
    root.mkdir()
    lines = ["seq1/frame00001.png 1 2 3 1 0 0 0", "seq1/frame00002.png -4.5 0.25 10 1 0 0 0"]
    (root / "dataset_train.txt").write_text(HEADER + "\n".join(lines) + "\n")
    (root / "dataset_test.txt").write_text(HEADER + "seq2/frame00001.png 0 0 0 1 0 0 0\n")
    for name in ("seq1/frame00001.png", "seq1/frame00002.png", "seq2/frame00001.png"):
        write_png(root / name)
    (root / "reconstruction.nvm").write_text(NVM_TEXT)
    return root


def test_reads_the_camera_block_only(tmp_path: Path) -> None:
    path = tmp_path / "model.nvm"
    path.write_text(NVM_TEXT)
    cameras, fixed_k = read_nvm_cameras(path)
    assert fixed_k is None and [c.name for c in cameras] == ["seq1/frame00001.jpg", "seq1/frame00002.jpg"]
    assert cameras[0].focal_px == 1600 and cameras[0].radial_k == -2e-08
    assert cameras[0].quaternion_w2c == (S, 0.0, 0.0, S) and cameras[1].centre == (-4.5, 0.25, 10.0)
    assert image_key("seq1\\frame00001.jpg") == image_key("seq1/frame00001.png") == "seq1/frame00001"


def test_cambridge_gets_the_models_focal_lengths_per_image(cambridge: Path) -> None:
    with pytest.warns(UserWarning, match="1 of 3 frames are not in the model"):
        scene = load_scene(cambridge)
    first, second, test = scene.intrinsics
    # The model's pixels are the 1920x1080 frames; the files here are 16x9, so f scales by 16 / 1920:
    # frame 1: 1600 * 16 / 1920 = 13.333...; frame 2: 1700.5 * 16 / 1920 = 14.170833...
    assert first.fx == pytest.approx(1600 * 16 / 1920) and first.fy == pytest.approx(1600 * 9 / 1080)
    assert second.fx == pytest.approx(14.170833333)
    assert (first.cx, first.cy) == (8.0, 4.5)
    # Frame 2 has k = 0: no distortion. The test frame is not in the model: PoseNet's 1670.48 * 16 / 1920.
    assert second.distortion is None and test.fx == pytest.approx(13.920666667)
    # The poses still come from the pose files, not from the model.
    np.testing.assert_allclose(scene.poses[1][:3, 3], [-4.5, 0.25, 10])


def test_distortion_matches_visualsfm_across_the_image(cambridge: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        camera = load_scene(cambridge).intrinsics[0].resized(1920, 1080)
    # kappa = k f^2 = -2e-8 * 1600^2 = -0.0512; to first order OpenCV's k1 = -kappa = 0.0512.
    assert camera.distortion.k1 == pytest.approx(0.0512, rel=0.05)
    # VisualSFM: a measured point x_d (pixels from the centre) is undistorted to x_d (1 + k |x_d|^2). OpenCV's
    # forward model must map that undistorted point back to the measurement, to well under a pixel.
    measured = np.array([[900.0, 500.0], [-300.0, 200.0], [50.0, -520.0], [0.0, 0.0]])  # (4, 2) from the centre
    undistorted = measured * (1 + -2e-08 * (measured**2).sum(axis=1, keepdims=True))
    pixels = camera.project(np.concatenate([undistorted / 1600, np.ones((4, 1))], axis=1))
    np.testing.assert_allclose(pixels - [960, 540], measured, atol=0.05)


def test_zero_k_is_no_distortion_and_a_folding_k_is_refused() -> None:
    assert opencv_distortion(0.0, 1600, 1100) is None
    # r_u = r_d (1 + kappa r_d^2) stops growing at r_d = sqrt(-1 / (3 kappa)): kappa = -1 folds at r_d = 0.577,
    # inside the 1100 / 1000 = 1.1 half-diagonal.
    with pytest.raises(ValueError, match="folds the image"):
        opencv_distortion(-1e-6, 1000, 1100)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("NVM_V2\n1\n", "expected the header 'NVM_V3'"),
        ("NVM_V3\n\nthree\n", "expected the number of cameras"),
        ("NVM_V3\n2\nseq1/a.jpg 1600 1 0 0 0 0 0 0 0 0\n", "file ends before camera 2 of 2"),
        ("NVM_V3\n1\nseq1/a.jpg 1600 1 0 0 0 0 0 0\n", "expected 11 fields"),
        ("NVM_V3\n1\nseq1/a.jpg -5 1 0 0 0 0 0 0 0 0\n", "focal length must be positive"),
        ("NVM_V3\n1\nseq1/a.jpg 1600 1 0 0 0 0 nan 0 0 0\n", "NaN in camera"),
    ],
)
def test_malformed_models_name_the_file_and_line(tmp_path: Path, text: str, problem: str) -> None:
    path = tmp_path / "reconstruction.nvm"
    path.write_text(text)
    with pytest.raises(SceneFormatError, match=problem) as caught:
        read_nvm_cameras(path)
    assert str(path) in str(caught.value)


def test_intrinsics_json_still_overrides_the_model(cambridge: Path) -> None:
    (cambridge / "intrinsics.json").write_text('{"width": 32, "height": 18, "fx": 20, "fy": 20, "cx": 16, "cy": 9}')
    scene = load_scene(cambridge)
    # intrinsics.json at 32x18 rescaled to the 16x9 files: f = 20 / 2 = 10 for every frame.
    assert {k.fx for k in scene.intrinsics} == {10.0}


def test_fixed_k_header_gives_the_models_frame_size(cambridge: Path) -> None:
    # FixedK fx cx fy cy = 800 320 800 240: the model's frames were 640x480 (twice the principal point), so on
    # the 16x9 files each axis scales on its own: f_x = 1600 * 16 / 640 = 40 and f_y = 1600 * 9 / 480 = 30.
    text = NVM_TEXT.replace("NVM_V3\n", "NVM_V3 FixedK 800 320 800 240\n", 1)
    (cambridge / "reconstruction.nvm").write_text(text)
    cameras, fixed_k = read_nvm_cameras(cambridge / "reconstruction.nvm")
    assert fixed_k == (800.0, 320.0, 800.0, 240.0) and len(cameras) == 2
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        first = load_scene(cambridge).intrinsics[0]
    assert (first.fx, first.fy) == (pytest.approx(40.0), pytest.approx(30.0))
