"""Export: ONNX Runtime reproduces torch on real frames, the metadata describes the model, outputs are in the
scene's metres with a positive-definite ROS covariance, TorchScript round trip, `lens regress export`."""

from __future__ import annotations

import json
import math

import numpy as np
import onnx
import pytest
import torch
from click.testing import CliRunner

from lens_core.cameras import SceneNormalization
from lens_core.cli import main
from lens_core.localizer import OnnxLocalizer, read_image, resize_image
from lens_core.regress import RegressError, load_regressor, read_checkpoint
from lens_core.regress.data import image_to_tensor
from lens_core.regress.export import (
    TORCHSCRIPT_METADATA_FILE,
    LocalizerModule,
    ModelMetadata,
    TorchLocalizer,
    export_torchscript,
)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def kitchen_frames(shared_data) -> list[np.ndarray]:
    """Four real 640x480 7-Scenes test frames (float32 (480, 640, 3) in [0, 1])."""
    paths = sorted((shared_data / "7scenes-redkitchen-subset" / "seq-02").glob("*.color.png"))[:4]
    assert len(paths) == 4
    return [read_image(path) for path in paths]


def test_onnx_runtime_matches_torch_on_real_frames(localize_checkpoint, exported_onnx, kitchen_frames, toy_scene_dir):
    torch_runner, onnx_runner = TorchLocalizer.from_checkpoint(localize_checkpoint), OnnxLocalizer(exported_onnx)
    toy = [read_image(path) for path in sorted((toy_scene_dir / "test").glob("*.png"))]
    for frames in (kitchen_frames, toy):
        batch = np.stack([torch_runner.prepare(frame) for frame in frames])  # (4, 3, 32, 48), the same pixels
        expected, got = torch_runner.run(batch), onnx_runner.run(batch)
        for name, a, b in zip(("position", "quaternion", "covariance"), got, expected, strict=True):
            assert a.shape == b.shape and a.dtype == np.float32, name
            # 1e-4 absolute, or relative for values of several metres (MobileNetV2 float32 sums differ that much).
            np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4, err_msg=name)
        one = onnx_runner.run(batch[2:3])  # the batch dimension is free: one image alone gives the same pose
        np.testing.assert_allclose(one[0], got[0][2:3], rtol=0, atol=1e-5)


def test_metadata_and_graph_describe_the_model(localize_checkpoint, exported_onnx, input_size):
    model = onnx.load(str(exported_onnx))
    metadata = json.loads({p.key: p.value for p in model.metadata_props}["lens"])
    checkpoint = read_checkpoint(localize_checkpoint)
    assert metadata["format"] == "lens-regressor" and metadata["format_version"] == 1
    assert (metadata["input_height"], metadata["input_width"]) == input_size
    assert metadata["input_name"] == "image" and metadata["input_layout"] == "NCHW"
    assert metadata["input_channels"] == "RGB" and metadata["input_range"] == [0, 1]
    assert metadata["resize"] == "bilinear-antialias" and metadata["normalization"]["in_graph"] is True
    assert metadata["normalization"]["mean"] == pytest.approx([0.485, 0.456, 0.406])
    assert SceneNormalization.from_dict(metadata["scene_normalization"]) == checkpoint.normalization
    assert metadata["scene_id"] == "indoor" and metadata["backbone"] == "mobilenet_v3_small"
    assert metadata["metrics"] == checkpoint.evaluation and metadata["metrics"]["frames"] == 4
    assert metadata["position_unit"] == "m" and metadata["output_names"] == ["position", "quaternion", "covariance"]
    (image,) = model.graph.input
    dims = [d.dim_param or d.dim_value for d in image.type.tensor_type.shape.dim]
    assert image.name == "image" and isinstance(dims[0], str) and dims[1:] == [3, *input_size]
    assert [o.name for o in model.graph.output] == ["position", "quaternion", "covariance"]


def test_outputs_are_in_scene_metres_with_a_ros_covariance(localize_checkpoint, kitchen_frames, input_size):
    regressor = load_regressor(localize_checkpoint)
    images = torch.stack([image_to_tensor(frame, input_size) for frame in kitchen_frames])  # (4, 3, 32, 48)
    with torch.inference_mode():
        prediction = regressor.model(images)
        identity = LocalizerModule(regressor.model, SceneNormalization())(images)
        # Centre (1, 2, 3) scene units, 0.5 normalised units per scene unit, 2 m per scene unit:
        # position = (x_n / 0.5 + (1, 2, 3)) * 2 = 4 x_n + (2, 4, 6); translation variances * (2 / 0.5)^2 = 16.
        scaled = LocalizerModule(regressor.model, SceneNormalization((1.0, 2.0, 3.0), 0.5, 2.0))(images)
    np.testing.assert_allclose(identity[0], prediction.translation, rtol=1e-6)
    np.testing.assert_allclose(scaled[0], 4 * prediction.translation + torch.tensor([2.0, 4.0, 6.0]), rtol=1e-5)
    np.testing.assert_array_equal(scaled[1], prediction.quaternion)
    sigma_r2 = prediction.rotation_variance  # (4,) the expected rotation angle, radians
    for covariance, translation_factor in ((identity[2], 1.0), (scaled[2], 16.0)):
        diagonal = torch.diagonal(covariance, dim1=-2, dim2=-1)  # (4, 6)
        np.testing.assert_allclose(diagonal[:, :3], translation_factor * prediction.translation_variance, rtol=1e-5)
        # Rotation block: pi (sigma_R^2)^2 / 8 rad^2 on rot x, y and z (lens_core.localizer.COVARIANCE_NOTE).
        np.testing.assert_allclose(diagonal[:, 3:], (math.pi * sigma_r2**2 / 8)[:, None].expand(-1, 3), rtol=1e-5)
        assert torch.equal(covariance, covariance.transpose(-1, -2))
        assert bool((torch.linalg.eigvalsh(covariance.double()) > 0).all())  # positive-definite


def test_training_resize_and_the_torch_free_resize_agree(kitchen_frames):
    # 640x480 -> 80x60 (factor 8) and -> 48x32 (non-integer factors): PIL's bilinear on float channels
    # widens its filter like torch's antialiased bilinear; measured gaps 3e-7 and 2e-6 (lens_core.regress.export).
    for size, bound in (((60, 80), 1e-6), ((32, 48), 1e-5)):
        for frame in kitchen_frames:
            gap = np.abs(resize_image(frame, size) - image_to_tensor(frame, size).numpy())
            assert gap.max() < bound, (size, gap.max())


def load_torchscript(path):
    """The module and metadata of a TorchScript file this test wrote. torch.jit.load runs the file's code, so the
    product never loads TorchScript (a user loads their own export in their own code); tests do, on their files."""
    extra = {TORCHSCRIPT_METADATA_FILE: ""}
    module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    return module.eval(), ModelMetadata.from_json(extra[TORCHSCRIPT_METADATA_FILE], path)


def test_torchscript_round_trip(localize_checkpoint, exported_onnx, kitchen_frames, tmp_path):
    path = export_torchscript(localize_checkpoint, tmp_path / "regressor.pt")
    module, metadata = load_torchscript(path)
    runner = TorchLocalizer.from_checkpoint(localize_checkpoint)
    batch = np.stack([runner.prepare(frame) for frame in kitchen_frames[:3]])  # 3: not the traced batch of 2
    with torch.inference_mode():
        got = [t.numpy() for t in module(torch.from_numpy(batch))]
    for a, b in zip(got, runner.run(batch), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)
    assert metadata == OnnxLocalizer(exported_onnx).metadata and metadata.raw["format"] == "lens-regressor"


def test_cli_export_writes_both_formats_and_names_bad_checkpoints(localize_checkpoint, tmp_path):
    runner = CliRunner()
    out = tmp_path / "model.pt"
    result = runner.invoke(main, ["regress", "export", str(localize_checkpoint), "--format", "torchscript",
                                  "--out", str(out), "--scene-id", "scene-7"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout)
    assert report["out"] == str(out) and report["bytes"] == out.stat().st_size > 0
    assert load_torchscript(out)[1].scene_id == "scene-7"
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "regress.json").write_text("{not json")
    result = runner.invoke(main, ["regress", "export", str(broken)])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert result.output.startswith(f"Error: {broken / 'regress.json'}") and len(result.output.splitlines()) == 1
    with pytest.raises(RegressError, match="regress.safetensors: file missing"):
        (copy := tmp_path / "no_weights").mkdir()
        (copy / "regress.json").write_text((localize_checkpoint / "regress.json").read_text())
        export_torchscript(copy, tmp_path / "x.pt")
