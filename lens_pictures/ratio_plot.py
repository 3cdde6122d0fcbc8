"""The picture that compares runs: the localisation error against the synthetic ratio (how many LENS views per
real training image a regressor saw). Torch-free (numpy and matplotlib's Agg canvas) and free of the project's
other packages, so the embedded pipeline (`lens_core.pipeline`) and the farm's command-line client
(`lens farm compare`, from downloaded metrics) draw the same picture.

    points = [RatioErrors(0.0, errors_real), RatioErrors(2.0, errors_lens)]
    plot_error_vs_ratio(points, path="error_vs_ratio.png", title="outdoor toy world")
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from lens_pictures.png import figure_png

QUARTILES = (25.0, 75.0)
"""The band drawn around each median: the interquartile range of the per-frame errors."""


class FrameErrors(Protocol):
    """Per-frame test errors of one run (`lens_core.metrics.PoseErrors` is one)."""

    translation_m: np.ndarray
    """(N,) distance between estimated and true camera centres, in metres (or the scene's unit)."""
    rotation_deg: np.ndarray
    """(N,) angle of the relative rotation, in degrees."""


@dataclass(frozen=True)
class ReportedErrors:
    """Per-frame test errors read back from a report (for example a farm job's metrics.json)."""

    translation_m: np.ndarray
    """(N,) translation errors, metres."""
    rotation_deg: np.ndarray
    """(N,) rotation errors, degrees."""


@dataclass(frozen=True)
class RatioErrors:
    """Test errors of one regressor and the synthetic ratio it was trained with."""

    ratio: float
    """Synthetic views per real training image (0: real images only)."""
    errors: FrameErrors
    """Per-frame translation (m) and rotation (deg) errors on the test split."""
    label: str = ""
    """What to call the run in tables (e.g. a job id); empty for none."""


def ratio_rows(points: Sequence[RatioErrors]) -> list[dict]:
    """One row per run, sorted by ratio: ratio, frames, medians and quartiles (for JSON reports and tables)."""
    rows = []
    for point in sorted(points, key=lambda p: p.ratio):
        t, r = np.asarray(point.errors.translation_m, float), np.asarray(point.errors.rotation_deg, float)
        t_low, t_high = np.percentile(t, QUARTILES)
        r_low, r_high = np.percentile(r, QUARTILES)
        rows.append({
            "ratio": float(point.ratio), "label": point.label, "frames": int(t.size),
            "median_translation_m": float(np.median(t)), "median_rotation_deg": float(np.median(r)),
            "translation_q25_m": float(t_low), "translation_q75_m": float(t_high),
            "rotation_q25_deg": float(r_low), "rotation_q75_deg": float(r_high),
        })
    return rows


def plot_error_vs_ratio(points: Sequence[RatioErrors], path: str | Path | None = None, title: str = "",
                        translation_unit: str = "m") -> bytes:
    """PNG of the median translation and rotation errors (bars: interquartile range) against the synthetic
    ratio, one point per run; also written to `path` when given."""
    if not points:
        raise ValueError("points: at least one run is needed")
    for point in points:
        if not np.isfinite(point.ratio) or point.ratio < 0:
            raise ValueError(f"points: ratio must be finite and >= 0, got {point.ratio}")
        if np.asarray(point.errors.translation_m).size == 0:
            raise ValueError(f"points: the run at ratio {point.ratio:g} has no test errors")
    rows = ratio_rows(points)
    ratios = np.array([row["ratio"] for row in rows])
    figure = Figure(figsize=(9, 3.6), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.subplots(1, 2)
    panels = (
        (axes[0], "translation", "m", f"median translation error ({translation_unit})"),
        (axes[1], "rotation", "deg", "median rotation error (deg)"),
    )
    for ax, name, unit, label in panels:
        medians = np.array([row[f"median_{name}_{unit}"] for row in rows])
        low = medians - np.array([row[f"{name}_q25_{unit}"] for row in rows])
        high = np.array([row[f"{name}_q75_{unit}"] for row in rows]) - medians
        ax.errorbar(ratios, medians, yerr=np.stack([low, high]), marker="o", capsize=4, linewidth=1.5)
        for ratio, median in zip(ratios, medians, strict=True):
            ax.annotate(f"{median:.3g}", (ratio, median), textcoords="offset points", xytext=(6, 6), fontsize=8)
        ax.set_xlabel("synthetic views per real image")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0)
        ax.set_xticks(ratios)
        ax.grid(alpha=0.3)
    figure.suptitle(title or "CoordiNet test error vs LENS synthetic ratio (bars: quartiles)")
    figure.tight_layout()
    return figure_png(figure, path)

