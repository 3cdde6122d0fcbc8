"""`load_scene(..., downscale=N)`: the dataset's own `images_N` copies or images shrunk as they load; and image
files checked at load, with errors that name the file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from lens_core.datasets import SceneError, load_scene
from lens_core.datasets.images import SceneImageError

# LLFF rotation columns [down, right, backwards]: the OpenCV identity camera.
DRB_IDENTITY = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
PHONE = (3024.0, 4032.0, 3200.0)  # h, w, focal of LLFF's phone originals


def llff_scene(root: Path, sizes: dict[str, tuple[int, int]], count: int = 2) -> Path:
    rows = []
    for i in range(count):
        matrix = np.concatenate([DRB_IDENTITY, [[float(i)], [0.0], [0.0]], np.reshape(PHONE, (3, 1))], axis=1)
        rows.append(np.concatenate([matrix.ravel(), [0.5, 4.0]]))
    root.mkdir(parents=True)
    np.save(root / "poses_bounds.npy", np.stack(rows))
    for folder, size in sizes.items():
        (root / folder).mkdir()
        for i in range(count):
            Image.new("RGB", size, (40 * i, 80, 120)).save(root / folder / f"IMG_{i:04d}.png")
    return root


def test_llff_downscale_8_reads_images_8(tmp_path: Path) -> None:
    root = llff_scene(tmp_path / "fern", {"images": (4032, 3024), "images_8": (504, 378)})
    scene = load_scene(root, downscale=8)
    camera = scene.intrinsics[0]
    # images_8 holds 504x378 copies of the 4032x3024 originals: f = 3200 / 8 = 400, centre (252, 189).
    assert (camera.width, camera.height, camera.fx, camera.fy) == (504, 378, 400.0, 400.0)
    assert (camera.cx, camera.cy) == (252.0, 189.0)
    assert scene.image(0).shape == (378, 504, 3)
    assert scene.image_names[0] == "images_8/IMG_0000.png"


def test_without_a_copy_the_originals_shrink_as_they_load(tmp_path: Path) -> None:
    root = llff_scene(tmp_path / "fern", {"images": (80, 60)})
    scene = load_scene(root, downscale=8)
    camera = scene.intrinsics[0]
    # 80x60 originals whose poses say 4032x3024: f = 3200 * 80 / 4032 = 63.492; shrunk by 8 -> 10x8 pixels
    # (60 / 8 = 7.5 rounds to 8) and f = 63.492 * 10 / 80 = 7.937 (x), 63.492 * 8 / 60 = 8.466 (y).
    assert (camera.width, camera.height) == (10, 8)
    assert camera.fx == pytest.approx(3200 * 80 / 4032 / 8) and camera.fy == pytest.approx(3200 * 60 / 3024 * 8 / 60)
    image = scene.image(1)
    assert image.shape == (8, 10, 3)
    # A flat colour (40, 80, 120) stays that colour under a box filter.
    np.testing.assert_allclose(image[3, 4], np.array([40, 80, 120]) / 255, atol=1e-6)


def test_downscale_of_a_tiny_nerf_array(tmp_path: Path) -> None:
    scene = load_scene("../shared/data/tiny-lego/tiny_nerf_data.npz", downscale=4)
    # 100x100 views with focal 138.889 -> 25x25 and f = 34.722.
    assert scene.image(0).shape == (25, 25, 3) and scene.intrinsics[0].fx == pytest.approx(138.889 / 4, rel=1e-4)
    full = load_scene("../shared/data/tiny-lego/tiny_nerf_data.npz").image(0)
    # The box filter is the mean of each 4x4 block.
    np.testing.assert_allclose(scene.image(0), full.reshape(25, 4, 25, 4, 3).mean(axis=(1, 3)), atol=1e-5)


def test_nerfstudio_downscale_keeps_names_and_scales_cameras(tmp_path: Path) -> None:
    root = tmp_path / "poster"
    for folder, size in (("images", (64, 48)), ("images_2", (32, 24))):
        (root / folder).mkdir(parents=True)
        for i in range(2):
            Image.new("RGB", size, (i, 0, 0)).save(root / folder / f"frame_{i:05d}.png")
    frames = [{"file_path": f"images/frame_{i:05d}.png", "transform_matrix": np.eye(4).tolist()} for i in range(2)]
    (root / "transforms.json").write_text(json.dumps(
        {"w": 64, "h": 48, "fl_x": 50, "fl_y": 52, "cx": 31, "cy": 23, "frames": frames,
         "train_filenames": ["images/frame_00000.png"], "test_filenames": ["images/frame_00001.png"]}
    ))
    scene = load_scene(root, downscale=2)
    camera = scene.intrinsics[1]
    # Half size: f = (25, 26), principal point (15.5, 11.5); the split lists still name images/.
    assert (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy) == (32, 24, 25, 26, 15.5, 11.5)
    assert scene.split == ("train", "test") and scene.image_names[1] == "images/frame_00001.png"
    assert scene.image(1).shape == (24, 32, 3)


@pytest.mark.parametrize("factor", [0, -2, 1.5, True, "4"])
def test_bad_downscale_names_the_field(factor) -> None:
    with pytest.raises(SceneError, match="downscale: must be a positive integer"):
        load_scene("../shared/data/tiny-lego/tiny_nerf_data.npz", downscale=factor)


def test_a_truncated_image_names_its_file(tmp_path: Path) -> None:
    root = llff_scene(tmp_path / "fern", {"images": (64, 48)}, count=3)
    broken = root / "images" / "IMG_0001.png"
    Image.fromarray(np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)).save(broken)
    broken.write_bytes(broken.read_bytes()[:-200])  # header intact, pixel data cut short
    scene = load_scene(root)
    with pytest.raises(SceneImageError, match=r"IMG_0001\.png: cannot read image") as caught:
        scene.image(1)
    assert caught.value.path == str(broken)
    seen = []
    failures = scene.check_images(on_image=seen.append)
    assert seen == [0, 1, 2] and [f.path for f in failures] == [str(broken)]


def test_not_an_image_names_its_file(tmp_path: Path) -> None:
    # Cambridge reads only the first image's header when it loads, so a bad second file surfaces on use.
    root = tmp_path / "ShopFacade"
    header = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
    (root / "seq1").mkdir(parents=True)
    (root / "dataset_train.txt").write_text(header + "seq1/a.png 0 0 0 1 0 0 0\nseq1/b.png 1 0 0 1 0 0 0\n")
    Image.new("RGB", (16, 9)).save(root / "seq1" / "a.png")
    (root / "seq1" / "b.png").write_bytes(b"not a png at all")
    scene = load_scene(root, downscale=2)
    with pytest.raises(SceneImageError, match=r"b\.png: cannot read image: cannot identify image file"):
        scene.image(1)
    assert [f.path for f in scene.check_images()] == [str(root / "seq1" / "b.png")]
    # LLFF reads every header as it loads: the same file is refused there, named.
    llff_root = llff_scene(tmp_path / "fern", {"images": (64, 48)})
    (llff_root / "images" / "IMG_0000.png").write_bytes(b"not a png at all")
    with pytest.raises(SceneError, match=r"IMG_0000\.png: cannot read image"):
        load_scene(llff_root)


def test_lens_scene_info_downscale_and_check(tmp_path: Path) -> None:
    from click.testing import CliRunner

    from lens_core.cli import main

    root = llff_scene(tmp_path / "fern", {"images": (4032, 3024), "images_8": (504, 378)}, count=2)
    runner = CliRunner()
    shrunk = runner.invoke(main, ["scene", "info", str(root), "--downscale", "8"])
    assert shrunk.exit_code == 0, shrunk.output
    # images_8 of the 4032x3024 originals: 504x378.
    assert json.loads(shrunk.stdout)["resolutions"] == [[504, 378]]
    checked = runner.invoke(main, ["scene", "info", str(root), "--downscale", "8", "--check"])
    assert checked.exit_code == 0 and json.loads(checked.stdout)["image_check"] == {"images": 2, "unreadable": []}
    broken = root / "images_8" / "IMG_0001.png"
    broken.write_bytes(broken.read_bytes()[:60])  # the header survives, the pixels do not
    failed = runner.invoke(main, ["scene", "info", str(root), "--downscale", "8", "--check"])
    assert failed.exit_code == 1 and "1 of 2 images cannot be read" in failed.output
    assert "IMG_0001.png: cannot read image" in failed.output and "Traceback" not in failed.output
    refused = runner.invoke(main, ["scene", "info", str(root), "--downscale", "0"])
    assert refused.exit_code == 2 and "--downscale" in refused.output
