"""`lens poses` end to end: toy worlds with their exact density, plain scenes, NeRF-W checkpoints and errors."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from lens_core.cli import main
from lens_core.datasets import load_scene
from lens_core.datasets.cambridge import read_pose_lines
from lens_core.datasets.toyworld import make_world
from lens_core.lens import DensityVolume, PoseQuery


def run(*args: str):
    return CliRunner().invoke(main, ["poses", *args], catch_exceptions=False)


def test_toyworld_indoor_writes_every_file(tmp_path):
    out = tmp_path / "out"
    result = run("--toyworld", "indoor", "--set", "resolution=16", "--ratio", "1", "--seed", "3", "--out", str(out))
    assert result.exit_code == 0, result.output
    query = PoseQuery.load(out / "pose_query.json")
    world = make_world("indoor")
    # ratio 1 x 200 training frames of the indoor toy world = 200 views.
    assert len(query) == 200 and query.seed == 3 and query.metric_scale == 1.0
    assert query.names[0] == "virtual/000000.png"
    # Indoor preset: every view within d_max = 0.5 m of a training camera and 0.2 m from matter
    # (the exact world distance, less one voxel diagonal of the r_v = 16 grid).
    centres = query.poses[:, :3, 3]
    to_train = np.linalg.norm(centres[:, None] - world.train_poses[None, :, :3, 3], axis=-1).min(axis=1)
    assert np.all(to_train <= 0.5 + 1e-9)
    volume = DensityVolume.load(out / "density_volume.npz")
    assert np.all(world.signed_distance(centres) >= 0.2 - volume.grid.spacing * np.sqrt(3))
    # Appearances interpolate two training ids.
    assert all(len(spec.ids) == 2 and set(spec.ids) <= set(range(200)) for spec in query.appearance)
    # The Cambridge txt holds the same poses.
    lines = read_pose_lines(out / "virtual_poses.txt")
    assert len(lines) == 200 and lines[0][1] == "virtual/000000.png"
    np.testing.assert_allclose(np.stack([pose for _, _, pose in lines]), query.poses, atol=1e-6)
    for name in ("top_down.png", "density_slice.png", "summary.json"):
        assert (out / name).stat().st_size > 0
    # The exact world is known: the exact density's volume is dense exactly where a cell centre is in
    # matter (precision = recall = 1), and no virtual camera stands inside matter.
    summary = json.loads((out / "summary.json").read_text())
    agreement = summary["volume_vs_exact_occupancy"]
    assert agreement["precision"] == 1.0 and agreement["recall"] == 1.0 and agreement["dense_cells"] == len(volume)
    assert summary["virtual_cameras_inside_matter"] == 0.0
    assert summary["opacity_threshold"] == pytest.approx(0.14)


def write_tiny_nerf(path, count: int = 12) -> None:
    angles = np.linspace(0, 2 * np.pi, count, endpoint=False)
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, 0, 3], poses[:, 1, 3] = 2 * np.cos(angles), 2 * np.sin(angles)
    np.savez(path, images=np.zeros((count, 8, 8, 3), dtype=np.float32), poses=poses, focal=np.float64(10.0))


def test_plain_scene_needs_a_checkpoint_or_no_volume(tmp_path):
    scene_path = tmp_path / "tiny.npz"
    write_tiny_nerf(scene_path)
    refused = CliRunner().invoke(main, ["poses", str(scene_path), "--out", str(tmp_path / "a")])
    assert refused.exit_code != 0 and "a scene has no density field" in refused.output
    result = run(str(scene_path), "--no-volume", "--ratio", "2", "--set", "max_train_distance=1.5",
                 "--out", str(tmp_path / "b"))
    assert result.exit_code == 0, result.output
    # The tiny-NeRF split keeps the last min(6, 12 // 10) = 1 frame for test: 11 train x 2 = 22 views.
    assert len(PoseQuery.load(tmp_path / "b" / "pose_query.json")) == 22
    assert not (tmp_path / "b" / "density_volume.npz").exists()
    assert load_scene(scene_path).metric_scale is None  # so 1.5 was taken in scene units


def test_bad_options_give_clear_errors(tmp_path):
    runner = CliRunner()
    bogus = runner.invoke(main, ["poses", "--toyworld", "indoor", "--set", "colour=red", "--out", str(tmp_path)])
    assert bogus.exit_code != 0 and "unknown parameter 'colour'" in bogus.output
    no_scene = runner.invoke(main, ["poses", "--out", str(tmp_path)])
    assert no_scene.exit_code != 0 and "no scene" in no_scene.output
    # d_sigma = 5 m cannot fit in the 9 x 7 m room: a clear VirtualCameraError, not a traceback.
    crowded = runner.invoke(main, ["poses", "--toyworld", "indoor", "--set", "resolution=8", "--set",
                                   "min_density_distance=5", "--set", "max_ratio=4", "--out", str(tmp_path / "c")])
    assert crowded.exit_code == 1 and "cannot place n=2000 virtual cameras" in crowded.output
    assert "Traceback" not in crowded.output


def test_nerf_checkpoint_density_is_used(tmp_path):
    import torch

    from lens_core.nerf.bounds import fit_scene_bounds
    from lens_core.nerf.checkpoint import save_checkpoint
    from lens_core.nerf.config import FieldConfig, NerfConfig
    from lens_core.nerf.model import NerfW

    torch.set_num_threads(1)
    torch.manual_seed(0)
    scene = make_world("indoor").scene()
    config = NerfConfig(field=FieldConfig(depth=2, width=16, skips=(), position_frequencies=2, direction_frequencies=1,
                                          colour_width=16, transient_depth=1, transient_width=8, appearance_dim=4,
                                          transient_dim=4))
    bounds = fit_scene_bounds(scene)
    model = NerfW(config, [int(i) for i in scene.appearance_ids[scene.indices("train")]], aabb=bounds.aabb)
    checkpoint = save_checkpoint(tmp_path / "ckpt", model, bounds, scene_name=scene.name)
    missing_scene = CliRunner().invoke(main, ["poses", str(checkpoint), "--out", str(tmp_path / "x")])
    assert missing_scene.exit_code != 0 and "no scene" in missing_scene.output
    # An untrained field: a threshold of 1e12 per metre keeps no cell, so only d_max prunes.
    result = run(str(checkpoint), "--toyworld", "indoor", "--set", "resolution=8", "--set", "density_threshold=1e12",
                 "--ratio", "0.5", "--out", str(tmp_path / "out"))
    assert result.exit_code == 0, result.output
    assert "density: NeRF-W checkpoint" in result.output
    volume = DensityVolume.load(tmp_path / "out" / "density_volume.npz")
    assert len(volume) == 0 and volume.grid.size > 0
    assert len(PoseQuery.load(tmp_path / "out" / "pose_query.json")) == 100
