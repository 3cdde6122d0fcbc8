"""Contact sheet layout, by hand."""

import numpy as np
import pytest

from lens_core.contact_sheet import contact_sheet
from lens_pictures.png import to_uint8


def test_layout_by_hand():
    # 5 images of 2x3 in 3 columns with a 1 px gap: 2 rows -> height 2*2+1 = 5, width 3*3+2*1 = 11.
    images = [np.full((2, 3, 3), k / 4, dtype=np.float32) for k in range(5)]
    sheet = contact_sheet(images, columns=3, gap=1, min_tile_width=1)
    assert sheet.shape == (5, 11, 3) and sheet.dtype == np.uint8
    # Image 4 (value 1.0 -> 255) sits at row 1, column 1: top 3, left 4.
    assert np.all(sheet[3:5, 4:7] == 255)
    # Image 1 (0.25 -> round(63.75) = 64) at row 0, column 1.
    assert np.all(sheet[0:2, 4:7] == 64)
    # The gap between columns 0 and 1 is white; image 0 is black.
    assert np.all(sheet[0:2, 3] == 255) and np.all(sheet[0:2, 0:3] == 0)


def test_errors_and_conversion():
    with pytest.raises(ValueError, match="images"):
        contact_sheet([])
    with pytest.raises(ValueError, match="columns"):
        contact_sheet([np.zeros((1, 1, 3))], columns=0)
    assert to_uint8(np.array([[[0.5, 2.0, -1.0]]])).tolist() == [[[128, 255, 0]]]


def test_small_renders_are_enlarged_by_whole_pixels():
    # 16 renders of 40x30: the smallest whole zoom reaching 160 px is 4, so tiles are 160x120 and 4 columns with
    # 2 px gaps make 4 * 160 + 3 * 2 = 646 by 4 * 120 + 3 * 2 = 486 pixels (it was 166x126).
    rng = np.random.default_rng(0)
    images = [rng.random((30, 40, 3)).astype(np.float32) for _ in range(16)]
    sheet = contact_sheet(images, columns=4)
    assert sheet.shape == (486, 646, 3)
    # Pixel (row 2, column 5) of image 0 fills the 4x4 block at rows 8-11, columns 20-23.
    block = sheet[8:12, 20:24]
    assert np.all(block == to_uint8(images[0][2:3, 5:6])[0, 0])
    # Wide images are left as they are.
    assert contact_sheet([np.zeros((10, 200, 3))], columns=1).shape == (10, 200, 3)
