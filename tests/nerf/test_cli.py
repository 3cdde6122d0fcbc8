"""`lens nerf train` and `lens nerf render` end to end on a tiny scene written as a tiny-NeRF .npz."""

import json

import numpy as np
from click.testing import CliRunner
from PIL import Image

from lens_core.cameras import Intrinsics, opencv_to_opengl
from lens_core.cli import main
from lens_core.lens.pose_query import AppearanceSpec, PoseQuery


def write_npz(path, scene):
    images = np.stack([scene.image(i) for i in range(len(scene))])
    np.savez(path, images=images, poses=opencv_to_opengl(scene.poses), focal=np.float64(scene.intrinsics[0].fx))


def test_train_then_render_a_pose_query(tmp_path, sphere_scene):
    npz = tmp_path / "sphere.npz"
    write_npz(npz, sphere_scene)
    runner = CliRunner()
    result = runner.invoke(main, ["nerf", "train", str(npz), "--out", str(tmp_path / "ck"), "--preset", "fast",
                                  "--iterations", "2", "--batch-rays", "128", "--near", "1", "--far", "5",
                                  "--no-progress"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output[result.output.index("{"):])
    # The tiny-NeRF reader makes test frames only for N >= 10 frames: all 6 train, no held-out PSNR.
    assert summary["steps"] == 2 and summary["psnr_db"] is None
    assert (tmp_path / "ck" / "checkpoint.json").is_file()

    camera = Intrinsics.from_fov(6, 4, 50.0)
    # tiny-NeRF frames get appearance ids 0..N-1.
    query = PoseQuery("sphere", ("virtual/000000.png", "virtual/000001.png"), sphere_scene.poses[:2], (camera,) * 2,
                      (AppearanceSpec.single(0), AppearanceSpec((1, 4), (0.3, 0.7))), None, 0)
    query.save(tmp_path / "query.json")
    out = tmp_path / "renders"
    result = runner.invoke(main, ["nerf", "render", str(tmp_path / "ck"), "--poses", str(tmp_path / "query.json"),
                                  "--out", str(out), "--depth", "--no-progress"])
    assert result.exit_code == 0, result.output
    for i in range(2):
        with Image.open(out / "virtual" / f"00000{i}.png") as image:
            assert image.size == (6, 4) and image.mode == "RGB"
        assert np.load(out / "virtual" / f"00000{i}.depth.npy").shape == (4, 6)


def test_render_refuses_a_file_that_is_not_a_checkpoint(tmp_path):
    bogus = tmp_path / "weights.bin"
    bogus.write_bytes(b"\x80\x04not a checkpoint")
    query = PoseQuery("s", ("a.png",), np.eye(4)[None], (Intrinsics.from_fov(2, 2, 50.0),),
                      (AppearanceSpec.single(0),), None, 0)
    query.save(tmp_path / "query.json")
    result = CliRunner().invoke(main, ["nerf", "render", str(bogus), "--poses", str(tmp_path / "query.json"),
                                       "--out", str(tmp_path / "out")])
    assert result.exit_code != 0
    assert "weights.bin: not a LENS NeRF checkpoint" in result.output


def test_depth_weight_on_a_scene_without_depth_maps_is_a_clear_error(tmp_path, sphere_scene):
    npz = tmp_path / "sphere.npz"
    write_npz(npz, sphere_scene)
    result = CliRunner().invoke(main, ["nerf", "train", str(npz), "--out", str(tmp_path / "ck"), "--iterations", "1",
                                       "--lambda-depth", "1", "--no-progress"])
    assert result.exit_code == 1
    assert "train.lambda_depth: scene 'sphere' has no depth maps" in result.output
    assert "Traceback" not in result.output
    result = CliRunner().invoke(main, ["nerf", "train", str(npz), "--out", str(tmp_path / "ck"), "--iterations", "1",
                                       "--lambda-distortion", "-1", "--no-progress"])
    assert result.exit_code == 1 and "lambda_distortion" in result.output
