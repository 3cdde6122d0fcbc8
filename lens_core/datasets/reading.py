"""Shared helpers for the text-based scene readers: every failure is a SceneFormatError
naming the file, the line when there is one, and the problem."""

from __future__ import annotations

import math
from pathlib import Path

from lens_core.datasets.errors import SceneFormatError
from lens_core.datasets.images import image_size


def read_lines(path: Path) -> list[str]:
    """The lines of a UTF-8 text file (a byte-order mark is dropped)."""
    try:
        return path.read_text(encoding="utf-8-sig").splitlines()
    except FileNotFoundError:
        raise SceneFormatError(path, "file missing") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneFormatError(path, f"cannot read text file: {exc}") from None


def parse_number(token: str, path: Path, line_no: int, what: str) -> float:
    """A finite float from one token of line `line_no` of `path`; `what` names the quantity."""
    try:
        value = float(token)
    except ValueError:
        raise SceneFormatError(path, f"invalid number {token!r} in {what}", line_no) from None
    if not math.isfinite(value):
        raise SceneFormatError(path, f"{'NaN' if math.isnan(value) else 'infinite value'} in {what}", line_no)
    return value


def checked_image_size(path: Path) -> tuple[int, int]:
    """(width, height) from an image header."""
    try:
        return image_size(path)
    except FileNotFoundError:
        raise SceneFormatError(path, "image file missing") from None
    except OSError as exc:
        raise SceneFormatError(path, f"cannot read image header: {exc}") from None
