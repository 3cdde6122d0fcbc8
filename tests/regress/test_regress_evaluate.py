"""The error CDF plot's threshold bands, by hand."""

from __future__ import annotations

import numpy as np


def test_threshold_summary_counts_frames_inside_both_bounds():
    from lens_core.metrics import PoseErrors
    from lens_core.regress.evaluate import plot_error_cdf, threshold_summary

    # Four frames: (0.1 m, 1 deg) is inside both pairs; (0.3 m, 1 deg) and (0.2 m, 3 deg) only inside 0.5 m / 5 deg;
    # (0.4 m, 9 deg) inside neither. So 1/4 = 25% and 3/4 = 75%.
    errors = PoseErrors(translation_m=np.array([0.1, 0.3, 0.2, 0.4]), rotation_deg=np.array([1.0, 1.0, 3.0, 9.0]))
    assert threshold_summary(errors) == "25% within 0.25 m / 2 deg, 75% within 0.5 m / 5 deg"
    assert plot_error_cdf({"real": errors})[:4] == b"\x89PNG"
    assert plot_error_cdf(errors, translation_unit="scene units")[:4] == b"\x89PNG"  # no metric bands drawn
