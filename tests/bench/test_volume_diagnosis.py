"""bench/volume_diagnosis.py's cell classes and per-class figures, by hand."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))

from volume_diagnosis import cell_classes, class_figures  # noqa: E402


def half_space(points: np.ndarray) -> np.ndarray:
    """Matter where x > 1."""
    return points[:, 0] > 1.0


def test_cells_next_to_free_space_are_surface_and_deeper_ones_interior():
    # Spacing 0.5 along x: x = 0.75 is free; x = 1.25 is matter with a free neighbour at 0.75 (surface);
    # x = 1.75 is matter whose neighbours 1.25 and 2.25 (and the y, z ones at the same x) are all matter (interior).
    centres = np.array([[0.75, 0, 0], [1.25, 0, 0], [1.75, 0, 0]])
    classes = cell_classes(half_space, centres, spacing=0.5)
    assert classes["free"].tolist() == [True, False, False]
    assert classes["surface"].tolist() == [False, True, False]
    assert classes["interior"].tolist() == [False, False, True]


def test_class_figures_count_the_dense_share_and_the_surface_above_the_free_p99():
    # 4 free cells with density 0, 0, 0, 1; np.quantile's p99 (linear) of them is 0 + 0.97 * (1 - 0) = 0.97.
    # 2 surface cells, 0.5 and 2: above the threshold 1.5 is 1 of 2 (0.5), above the free p99 0.97 also 1 of 2.
    density = np.array([0.0, 0.0, 0.0, 1.0, 0.5, 2.0])
    free = np.array([True, True, True, True, False, False])
    classes = {"surface": ~free, "interior": np.zeros(6, dtype=bool), "free": free}
    figures = class_figures(density, classes, threshold=1.5)
    assert figures["free"]["p99"] == pytest.approx(0.97)
    assert figures["free"]["share_dense"] == 0.0
    assert figures["surface"]["median"] == pytest.approx(1.25)  # (0.5 + 2) / 2
    assert figures["surface"]["share_dense"] == 0.5
    assert figures["surface"]["share_above_free_p99"] == 0.5
    assert figures["interior"] == {"cells": 0, "median": None, "p90": None, "p99": None, "share_dense": None}
