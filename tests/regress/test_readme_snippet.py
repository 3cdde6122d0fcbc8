"""The README's "ONNX in your own code" snippet runs as printed, without torch, and gives lens localize's pose."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from lens_core.localizer import OnnxLocalizer, localize_one, read_image

REPO_ROOT = Path(__file__).resolve().parents[2]


def readme_snippet() -> str:
    text = (REPO_ROOT / "README.md").read_text()
    section = text[text.index("### ONNX in your own code"):]
    start = section.index("```python\n") + len("```python\n")
    return section[start:section.index("```", start)]


def test_readme_onnx_snippet_runs_torch_free_and_matches_the_localizer(exported_onnx, shared_data, tmp_path):
    frame = shared_data / "7scenes-redkitchen-subset" / "seq-02" / "frame-000000.color.png"  # 640x480
    shutil.copy(exported_onnx, tmp_path / "regressor.onnx")
    shutil.copy(frame, tmp_path / "frame.png")
    # Run the snippet as printed, then print its arrays as JSON, and whether torch got imported.
    code = readme_snippet() + (
        "\nimport sys\nprint(json.dumps({'position': position[0].tolist(), 'quaternion': quaternion_wxyz[0].tolist(),"
        " 'covariance': covariance[0].tolist(), 'torch': 'torch' in sys.modules}))\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, capture_output=True, text=True, check=True)
    *printed, answer = out.stdout.strip().splitlines()
    got = json.loads(answer)
    assert got["torch"] is False and printed[0].startswith("[")
    expected = localize_one(OnnxLocalizer(exported_onnx), read_image(frame), "frame.png")
    np.testing.assert_allclose(got["position"], expected.position, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got["quaternion"], expected.quaternion_wxyz, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got["covariance"], expected.covariance, rtol=1e-4, atol=1e-7)
