"""`lens localize`: reproduces `lens regress eval`'s errors, torch and ONNX agree, text / JSON / CSV, image
arguments, resizing with an aspect warning, and one-line errors naming the bad file."""

from __future__ import annotations

import csv
import io
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from PIL import Image

from lens_core.cli import main
from lens_core.datasets import load_scene
from lens_core.regress import evaluate, load_regressor

torch.set_num_threads(1)


def localize(*args: str):
    return CliRunner().invoke(main, ["localize", *map(str, args)])


def test_localize_reproduces_regress_eval_per_frame(localize_checkpoint, toy_scene_dir):
    result = localize(localize_checkpoint, toy_scene_dir / "test", "--scene", toy_scene_dir, "--json")
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    scene = load_scene(toy_scene_dir)
    errors = evaluate(load_regressor(localize_checkpoint), scene, "test", progress=False)
    test_names = [scene.image_names[i] for i in scene.indices("test")]
    assert [r["error"]["frame"] for r in report["results"]] == test_names  # test/000000.png .. test/000003.png
    np.testing.assert_allclose([r["error"]["translation_m"] for r in report["results"]], errors.translation_m,
                               rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose([r["error"]["rotation_deg"] for r in report["results"]], errors.rotation_deg,
                               rtol=1e-5, atol=1e-4)
    evaluated = json.loads(CliRunner().invoke(main, ["regress", "eval", str(localize_checkpoint),
                                                     str(toy_scene_dir)]).stdout)
    assert report["summary"]["frames_matched"] == evaluated["frames"] == 4
    assert report["summary"]["median_translation_m"] == pytest.approx(evaluated["median_translation_m"], rel=1e-5)
    assert report["summary"]["median_rotation_deg"] == pytest.approx(evaluated["median_rotation_deg"], rel=1e-5)
    for record in report["results"]:
        covariance = np.array(record["covariance"])
        assert np.array_equal(covariance, covariance.T) and np.linalg.eigvalsh(covariance).min() > 0
        pose = np.array(record["camera_to_world"])
        w, x, y, z = record["quaternion_wxyz"]
        assert record["quaternion_xyzw"] == [x, y, z, w] and w >= 0
        np.testing.assert_allclose(pose[:3, 3], record["position"])
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)
        assert record["seconds"] > 0 and record["warnings"] == []


def test_onnx_model_gives_the_torch_poses(localize_checkpoint, exported_onnx, toy_scene_dir):
    by_torch = json.loads(localize(localize_checkpoint, toy_scene_dir / "test", "--json").stdout)
    result = localize(exported_onnx, toy_scene_dir / "test", "--json")
    assert result.exit_code == 0, result.output
    by_onnx = json.loads(result.stdout)
    assert by_onnx["model"]["runtime"] == "OnnxLocalizer" and by_torch["model"]["runtime"] == "TorchLocalizer"
    for a, b in zip(by_onnx["results"], by_torch["results"], strict=True):
        assert a["name"] == b["name"]
        for key in ("position", "quaternion_wxyz", "covariance"):
            np.testing.assert_allclose(a[key], b[key], rtol=1e-4, atol=1e-4, err_msg=key)


def test_csv_and_text_carry_the_same_poses(exported_onnx, toy_scene_dir):
    report = json.loads(localize(exported_onnx, toy_scene_dir / "test", "--scene", toy_scene_dir, "--json").stdout)
    rows = list(csv.DictReader(io.StringIO(localize(exported_onnx, toy_scene_dir / "test", "--scene",
                                                    toy_scene_dir, "--csv").stdout)))
    assert len(rows) == 4
    for row, record in zip(rows, report["results"], strict=True):
        assert row["name"] == record["name"]
        np.testing.assert_allclose([float(row[k]) for k in ("x", "y", "z")], record["position"], rtol=1e-7)
        np.testing.assert_allclose([float(row[k]) for k in ("qx_ros", "qy_ros", "qz_ros", "qw_ros")],
                                   record["quaternion_xyzw"], rtol=1e-7)
        covariance = np.array([float(row[f"covariance_{i}"]) for i in range(36)]).reshape(6, 6)  # row-major
        np.testing.assert_allclose(covariance, record["covariance"], rtol=1e-7)
        assert float(row["translation_error_m"]) == pytest.approx(record["error"]["translation_m"], rel=1e-7)
    text = localize(exported_onnx, toy_scene_dir / "test" / "000001.png", "--scene", toy_scene_dir)
    assert text.exit_code == 0, text.output
    first = report["results"][1]
    assert "000001.png" in text.stdout and f"x={first['position'][0]:+.4f}" in text.stdout
    assert f"error          {first['error']['translation_m']:.4f} m" in text.stdout
    assert "1 image(s)" in text.stdout and "1 matched test frame(s)" in text.stdout


def test_image_arguments_folders_globs_and_repeats(exported_onnx, toy_scene_dir):
    test = toy_scene_dir / "test"
    result = localize(exported_onnx, test / "000002.png", test, f"{toy_scene_dir}/train/00000[01].png", "--json")
    assert result.exit_code == 0, result.output
    names = [r["name"] for r in json.loads(result.stdout)["results"]]
    # The file first, then the folder's other three (000002 not twice), then the glob's two, in sorted order.
    assert names == [str(test / f"{i:06d}.png") for i in (2, 0, 1, 3)] + \
        [str(toy_scene_dir / "train" / f"{i:06d}.png") for i in (0, 1)]


def test_other_sizes_are_resized_and_a_stretch_is_warned(exported_onnx, toy_scene_dir, shared_data, tmp_path):
    original = np.asarray(Image.open(toy_scene_dir / "test" / "000000.png").convert("RGB"))  # (32, 48, 3)
    Image.fromarray(np.repeat(np.repeat(original, 2, axis=0), 2, axis=1)).save(tmp_path / "double.png")  # 64x96
    kitchen = shared_data / "7scenes-redkitchen-subset" / "seq-02" / "frame-000000.color.png"  # 640x480
    result = localize(exported_onnx, tmp_path / "double.png", kitchen, "--scene", toy_scene_dir, "--json")
    assert result.exit_code == 0, result.output
    double, stretched = json.loads(result.stdout)["results"]
    # Same aspect (96 / 64 = 48 / 32): no stretch warning. 640 / 480 = 1.333 against 48 / 32 = 1.5: warned.
    assert not any("stretched" in w for w in double["warnings"])
    assert any("640x480" in w and "stretched" in w for w in stretched["warnings"])
    assert f"warning: {kitchen}: image is 640x480" in result.stderr
    # Neither file is a frame of the toy world's test split (the copy's name double.png is no frame's).
    assert double["error"] is None and any("not an image of a frame of scene" in w for w in double["warnings"])


def test_frames_are_matched_by_path_then_by_trailing_names(exported_onnx, toy_scene_dir, tmp_path):
    result = localize(exported_onnx, toy_scene_dir / "train" / "000000.png", "--scene", toy_scene_dir, "--json")
    (record,) = json.loads(result.stdout)["results"]
    assert record["error"] is None and record["warnings"] == [
        "is frame train/000000.png of scene 'indoor', in its train split, not test; no error reported"]
    result = localize(exported_onnx, toy_scene_dir / "train" / "000000.png", "--scene", toy_scene_dir,
                      "--split", "train", "--json")
    assert json.loads(result.stdout)["results"][0]["error"]["frame"] == "train/000000.png"
    # Copies outside the scene's folder: test/000001.png names one frame; a bare 000001.png names two
    # (train/000001.png and test/000001.png), so it matches none.
    (tmp_path / "test").mkdir()
    for target in (tmp_path / "test" / "000001.png", tmp_path / "000001.png"):
        target.write_bytes((toy_scene_dir / "test" / "000001.png").read_bytes())
    result = localize(exported_onnx, tmp_path / "test" / "000001.png", tmp_path / "000001.png", "--scene",
                      toy_scene_dir, "--json")
    copy, bare = json.loads(result.stdout)["results"]
    assert copy["error"]["frame"] == "test/000001.png" and bare["error"] is None


def one_line_error(result, *fragments: str) -> None:
    assert result.exit_code != 0, result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1, result.output
    for fragment in fragments:
        assert fragment in result.output, result.output


def test_bad_inputs_give_one_line_errors_naming_the_file(localize_checkpoint, exported_onnx, toy_scene_dir, tmp_path):
    good = toy_scene_dir / "test" / "000000.png"
    one_line_error(localize(exported_onnx, tmp_path / "missing.png"), f"{tmp_path / 'missing.png'}: no such file")
    (tmp_path / "notes.png").write_text("not an image at all")
    one_line_error(localize(exported_onnx, good, tmp_path / "notes.png"),
                   f"{tmp_path / 'notes.png'}: not a readable image")
    one_line_error(localize(exported_onnx, f"{tmp_path}/*.jpg"), "no file matches this pattern")
    (tmp_path / "empty").mkdir()
    one_line_error(localize(exported_onnx, tmp_path / "empty"), "folder holds no image files")
    (tmp_path / "model.onnx").write_bytes(b"\x08\x07garbage")
    one_line_error(localize(tmp_path / "model.onnx", good), f"{tmp_path / 'model.onnx'}: not a readable ONNX model")
    broken = tmp_path / "checkpoint"
    broken.mkdir()
    (broken / "regress.json").write_text((localize_checkpoint / "regress.json").read_text())
    (broken / "regress.safetensors").write_bytes(b"truncated")
    one_line_error(localize(broken, good), f"{broken / 'regress.safetensors'}: not a readable safetensors file")
    one_line_error(localize(tmp_path / "notes.png", good), "not a CoordiNet checkpoint")
    usage = localize(exported_onnx, good, "--json", "--csv")
    assert usage.exit_code == 2 and "Error: --json and --csv exclude each other" in usage.output


def test_onnx_path_imports_no_torch(exported_onnx, toy_scene_dir):
    # The base install has no torch: `lens localize MODEL.onnx` must run without importing it.
    code = ("import sys, json; from click.testing import CliRunner; from services.cli import main; "
            f"r = CliRunner().invoke(main, ['localize', {str(exported_onnx)!r}, {str(toy_scene_dir / 'test')!r}, "
            "'--json']); assert r.exit_code == 0, r.output; print(len(json.loads(r.stdout)['results']), "
            "'torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split() == ["4", "False"]
