"""Result pictures, worked by hand: the error-versus-synthetic-ratio plot and its table
(lens_pictures.ratio_plot), and the contact sheet of encoded views that render jobs store
(lens_core.contact_sheet.png_contact_sheet)."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from lens_core.contact_sheet import png_contact_sheet
from lens_core.metrics import PoseErrors
from lens_pictures.ratio_plot import RatioErrors, plot_error_vs_ratio, ratio_rows


def errors(translation, rotation) -> PoseErrors:
    return PoseErrors(np.asarray(translation, float), np.asarray(rotation, float))


def test_rows_are_sorted_by_ratio_with_medians_and_quartiles():
    lens = RatioErrors(5.0, errors([1, 2, 3, 4, 5], [10, 20, 30, 40]), "lens")
    real = RatioErrors(0.0, errors([2, 4], [50, 70]), "real")
    first, second = ratio_rows([lens, real])
    # Real only: median of (2, 4) = 3; linear quartiles 2 + 0.25 * 2 = 2.5 and 2 + 0.75 * 2 = 3.5.
    assert (first["label"], first["ratio"], first["frames"]) == ("real", 0.0, 2)
    assert (first["median_translation_m"], first["translation_q25_m"], first["translation_q75_m"]) == (3, 2.5, 3.5)
    # Ratio 5: translations 1..5 -> median 3, quartiles at positions 1 and 3 -> 2 and 4; rotations 10..40 ->
    # median 25, quartiles at positions 0.75 and 2.25 -> 17.5 and 32.5.
    assert (second["median_translation_m"], second["translation_q25_m"], second["translation_q75_m"]) == (3, 2, 4)
    assert (second["median_rotation_deg"], second["rotation_q25_deg"], second["rotation_q75_deg"]) == (25, 17.5, 32.5)


def test_plot_is_a_png_and_written(tmp_path):
    points = [RatioErrors(0.0, errors([2, 4], [50, 70])), RatioErrors(2.0, errors([1, 3], [20, 40]))]
    png = plot_error_vs_ratio(points, path=tmp_path / "plots" / "error_vs_ratio.png", title="toy")
    assert (tmp_path / "plots" / "error_vs_ratio.png").read_bytes() == png
    image = Image.open(io.BytesIO(png))
    assert image.format == "PNG" and image.size == (900, 360)  # 9 x 3.6 inches at 100 dpi


def test_bad_points_are_refused():
    with pytest.raises(ValueError, match="at least one run"):
        plot_error_vs_ratio([])
    with pytest.raises(ValueError, match="ratio must be finite and >= 0"):
        plot_error_vs_ratio([RatioErrors(-1.0, errors([1], [1]))])
    with pytest.raises(ValueError, match="no test errors"):
        plot_error_vs_ratio([RatioErrors(1.0, errors([], []))])


def encoded(colour, size=(4, 2)) -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", size, colour).save(buffer, format="PNG")
    return buffer.getvalue()


def test_contact_sheet_of_encoded_views():
    views = [encoded((255, 0, 0)), encoded((0, 255, 0)), encoded((0, 0, 255))]
    sheet = np.asarray(Image.open(io.BytesIO(png_contact_sheet(views, columns=2, tile_width=8, gap=1))))
    # 4x2 views scaled to 8 wide keep their aspect: 8x4 tiles. 2 columns, 2 rows, 1 px gaps:
    # height 2 * 4 + 1 = 9, width 2 * 8 + 1 = 17.
    assert sheet.shape == (9, 17, 3)
    assert (sheet[0:4, 0:8] == (255, 0, 0)).all() and (sheet[0:4, 9:17] == (0, 255, 0)).all()
    assert (sheet[5:9, 0:8] == (0, 0, 255)).all()  # the third view starts row 1 at top 4 + 1
    assert (sheet[5:9, 9:17] == 255).all() and (sheet[4] == 255).all()  # empty cell and gap are white
    with pytest.raises(ValueError, match="at least one image"):
        png_contact_sheet([])
