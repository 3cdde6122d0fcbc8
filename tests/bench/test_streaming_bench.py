"""bench/streaming_trainer.py's arithmetic, by hand."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from streaming_trainer import Row, summarise  # noqa: E402


def row(mode: str, seed: int, total: float, first: float, render: float, train: float, error: float) -> Row:
    return Row(mode=mode, seed=seed, total_s=total, first_regressor_s=first, last_view_s=first + 10, render_s=render,
               train_s=train, median_translation_m=error, steps=100, synthetic_frames=96)


def test_reductions_bounds_and_the_accuracy_check():
    rows = [row("batch", 0, 200.0, 150.0, 60.0, 80.0, 0.50), row("streaming", 0, 140.0, 40.0, 60.0, 90.0, 0.52),
            row("batch", 1, 100.0, 70.0, 40.0, 40.0, 0.40), row("streaming", 1, 80.0, 20.0, 40.0, 50.0, 0.60)]
    summary = summarise(rows)
    # Seed 0: 1 - 140 / 200 = 0.30; seed 1: 1 - 80 / 100 = 0.20; mean 0.25, just the goal.
    assert summary["total_reduction_per_seed"] == pytest.approx([0.30, 0.20])
    assert summary["total_reduction_mean"] == pytest.approx(0.25) and summary["meets_goal"]
    assert summary["total_reduction_range"] == pytest.approx([0.20, 0.30])
    # The most streaming could save: min(render, 0.75 x train) / total: min(60, 60) / 200 = 0.30; min(40, 30) / 100.
    assert summary["overlap_bound_per_seed"] == pytest.approx([0.30, 0.30])
    assert summary["first_regressor_s"] == {"batch": [150.0, 70.0], "streaming": [40.0, 20.0]}
    # Streaming's mean error (0.52 + 0.60) / 2 = 0.56 lies outside batch's 0.40..0.50.
    assert summary["streaming_error_within_batch_spread"] is False
    rows[3] = row("streaming", 1, 80.0, 20.0, 40.0, 50.0, 0.44)  # mean 0.48: inside
    assert summarise(rows)["streaming_error_within_batch_spread"] is True


def test_a_seed_without_both_modes_is_left_out():
    summary = summarise([row("batch", 0, 200.0, 150.0, 60.0, 80.0, 0.5),
                         row("streaming", 1, 90.0, 30.0, 40.0, 40.0, 0.5)])
    assert summary["seeds"] == [] and summary["total_reduction_mean"] is None and not summary["meets_goal"]
