"""bench/demo_under_load.py: which figures a seeded rerun must reproduce, and the checkpoint hashes it compares."""

from __future__ import annotations

import hashlib
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from demo_under_load import checkpoint_hashes, figures  # noqa: E402


def test_figures_keep_steps_and_errors_and_drop_throughputs():
    report = [{"name": "nerf", "seconds": 283.4, "outputs": {},
               "numbers": {"steps": 600, "train_rays_per_s": 966.0, "test_psnr_db": 24.02}},
              {"name": "lens", "seconds": 2.4, "outputs": {}, "numbers": {"dense_points": 3051}}]
    # Wall seconds and rays/s depend on the load; steps, PSNR and dense points must not.
    assert figures(report) == {"nerf": {"steps": 600, "test_psnr_db": 24.02}, "lens": {"dense_points": 3051}}


def test_checkpoint_hashes_cover_every_safetensors_file_by_relative_path(tmp_path):
    (tmp_path / "nerf").mkdir()
    (tmp_path / "nerf" / "model.safetensors").write_bytes(b"abc")
    (tmp_path / "regress_real").mkdir()
    (tmp_path / "regress_real" / "model.safetensors").write_bytes(b"abd")
    (tmp_path / "nerf" / "config.json").write_text("{}")  # not a checkpoint: not hashed
    # sha256("abc") is the FIPS 180-2 test vector ba7816bf...15ad.
    assert checkpoint_hashes(tmp_path) == {
        "nerf/model.safetensors": "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad",
        "regress_real/model.safetensors": hashlib.sha256(b"abd").hexdigest(),
    }
