"""The NeRF benches' figures from an evaluation history (bench/nerf_common.py): time to a target PSNR, PSNR at
a given training time, and the spread over repeats."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from nerf_common import first_reaching, psnr_at_seconds, spread  # noqa: E402

# Held-out PSNR every 25 steps; the last entry is the budget's.
HISTORY = [
    {"step": 25, "seconds": 10.0, "psnr_db": 14.0},
    {"step": 50, "seconds": 18.5, "psnr_db": 19.9},
    {"step": 75, "seconds": 26.0, "psnr_db": 20.4},
    {"step": 100, "seconds": 33.0, "psnr_db": 19.8},
]


def test_time_to_target_is_the_first_evaluation_at_or_above_it():
    # 20 dB: step 50 has 19.9 (short), step 75 has 20.4, the first at or above; step 100 falls back but is later.
    assert first_reaching(HISTORY, 20.0) == {"step": 75, "seconds": 26.0, "psnr_db": 20.4}
    # Exactly the target counts: 19.9 at step 50.
    assert first_reaching(HISTORY, 19.9)["step"] == 50
    assert first_reaching(HISTORY, 21.0) is None


def test_psnr_at_equal_time_is_the_last_evaluation_within_it():
    # 30 s: steps 25 (10 s), 50 (18.5 s), 75 (26 s) are within, 100 (33 s) is not -> step 75.
    assert psnr_at_seconds(HISTORY, 30.0)["step"] == 75
    # Past the budget: the final evaluation.
    assert psnr_at_seconds(HISTORY, 500.0)["psnr_db"] == 19.8
    # Before the first evaluation: nothing to read.
    assert psnr_at_seconds(HISTORY, 5.0) is None


def test_spread_skips_repeats_without_a_value():
    # 26.0, 30.0 and a repeat that never reached the target: mean (26 + 30) / 2 = 28 over n = 2.
    assert spread([26.0, None, 30.0]) == {"mean": 28.0, "min": 26.0, "max": 30.0, "n": 2}
    assert spread([None, None]) == {"mean": None, "min": None, "max": None, "n": 0}
