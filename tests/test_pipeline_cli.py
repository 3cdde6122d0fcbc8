"""`lens pipeline` / `lens demo` as users run them (the real executable): the plan first, clear errors, no traceback."""

import os
import subprocess
from pathlib import Path

from lens_core.cli.regress import BACKBONE_CHOICES
from lens_core.regress.config import BACKBONES

REPO_ROOT = Path(__file__).resolve().parents[1]
LENS = str(REPO_ROOT / ".venv" / "bin" / "lens")


def lens(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([LENS, *args], cwd=REPO_ROOT, env={**os.environ, **(env or {})}, capture_output=True,
                          text=True, timeout=300)


def test_missing_weights_stop_the_pipeline_after_the_plan_naming_the_fetch_command(shared_data, tmp_path):
    result = lens("pipeline", str(shared_data / "7scenes-redkitchen-subset"), "--out", str(tmp_path / "run"),
                  env={"TORCH_HOME": str(tmp_path / "empty-torch-home")})
    assert result.returncode == 1, result.stderr
    # The plan: 10 views x 144 training frames, rendered at the cpu regressor's 80x60 input.
    assert "1440 virtual views rendered at 80x60 (6,912,000 rays)" in result.stdout
    assert "1500 steps on 640x480 images" in result.stdout
    expected = tmp_path / "empty-torch-home" / "hub" / "checkpoints" / "mobilenet_v2-b0353104.pth"
    assert f"Error: {expected}: ImageNet weights for mobilenet_v2 not found; run python scripts/fetch_weights.py" \
        in result.stderr
    assert "Traceback" not in result.stderr
    assert not (tmp_path / "run" / "nerf").exists()  # nothing trained before the check


def test_bad_render_size_names_the_option(shared_data, tmp_path):
    result = lens("pipeline", str(shared_data / "7scenes-redkitchen-subset"), "--out", str(tmp_path),
                  "--render-size", "60by80")
    assert result.returncode == 2
    assert "--render-size" in result.stderr and "expected HEIGHTxWIDTH such as 120x160, got '60by80'" in result.stderr


def test_the_options_are_steps_and_the_backbones_match_the_library():
    assert BACKBONE_CHOICES == BACKBONES
    demo = lens("demo", "--help").stdout
    assert "--nerf-steps" in demo and "--nerf-max-minutes" in demo and "--nerf-seconds" not in demo
    train = lens("regress", "train", "--help").stdout
    assert "--pretrained / --random-init" in train and "mobilenet_v2" in train


def test_active_placement_prints_its_rounds_in_the_plan(shared_data, tmp_path):
    # Missing weights stop the run after the plan, so this checks the plan alone: 1,440 views in 3 rounds of 720,
    # 360, 360 from a pool of 5,760; rounds 1 and 2 score 5,040 + 4,680 = 9,720 candidates at 40x30 = 1,200 rays
    # each, 11,664,000 rays; 2 scoring regressors of the run's 600 steps.
    result = lens("pipeline", str(shared_data / "7scenes-redkitchen-subset"), "--out", str(tmp_path / "run"),
                  "--placement", "active", "--rounds", "3", env={"TORCH_HOME": str(tmp_path / "empty-torch-home")})
    assert result.returncode == 1, result.stderr
    assert ("active   placed in rounds: 2 scoring regressor(s) of 600 steps, 11,664,000 rays of cheap candidate "
            "renders") in result.stdout
    bad = lens("pipeline", str(shared_data / "7scenes-redkitchen-subset"), "--out", str(tmp_path / "bad"),
               "--rounds", "0")
    assert bad.returncode == 2 and "--rounds" in bad.stderr and "Traceback" not in bad.stderr
