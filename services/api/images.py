"""Images sent to the localizer: decoded safely (format, byte and pixel limits, modes), then turned into the
exported regressor's input as training does it, torch-free: `lens_core.localizer.resize_image` (PIL's bilinear
filter on float channels, antialiased like training's F.interpolate(antialias=True)).
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from lens_core.localizer import aspect_warning, resize_image

FORMATS = ("PNG", "JPEG", "WEBP", "BMP")
"""Image formats accepted (PIL's names)."""
FORMAT_NAMES = "PNG, JPEG, WebP or BMP"
EXIF_ORIENTATION = 0x0112
_OPAQUE = (255, 255)
_REFUSED_MODES = {
    "CMYK": "CMYK images are not supported (their colours depend on a print profile): convert to RGB first",
    "I;16": "16-bit images are not supported: send 8-bit RGB, as the regressor was trained on",
    "I;16B": "16-bit images are not supported: send 8-bit RGB, as the regressor was trained on",
    "I;16L": "16-bit images are not supported: send 8-bit RGB, as the regressor was trained on",
    "I;16N": "16-bit images are not supported: send 8-bit RGB, as the regressor was trained on",
    "I": "32-bit integer images are not supported: send 8-bit RGB, as the regressor was trained on",
    "F": "32-bit float images are not supported: send 8-bit RGB, as the regressor was trained on",
}
_CONVERTED_MODES = {
    "L": "grayscale image: its channel is used as R, G and B",
    "1": "black-and-white image: used as grayscale RGB",
    "YCbCr": None,
    "P": None,
}


@dataclass(frozen=True)
class ImageLimits:
    """What one image may be before it is decoded."""

    max_bytes: int
    """Largest encoded size, bytes."""
    max_pixels: int
    """Largest width x height (decompression-bomb limit, checked from the header before decoding)."""


class ImageRejected(ValueError):
    """An image the localizer cannot take; `code` names the kind of problem, the message says what to do."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True, eq=False)
class DecodedImage:
    """An image as 8-bit RGB pixels, with what was done to get there."""

    pixels: np.ndarray
    """(h, w, 3) uint8 RGB."""
    format: str
    """The file's format (PIL's name: PNG, JPEG...)."""
    warnings: tuple[str, ...]
    """Conversions made (grayscale to RGB, EXIF rotation, opaque alpha dropped, first animation frame)."""

    @property
    def width(self) -> int:
        return int(self.pixels.shape[1])

    @property
    def height(self) -> int:
        return int(self.pixels.shape[0])


def decode_image(data: bytes, limits: ImageLimits) -> DecodedImage:
    """The 8-bit RGB pixels of an encoded image; ImageRejected naming the problem for anything else: not an
    image, over the byte or pixel limits, truncated or corrupt, or a mode that has no safe RGB reading (CMYK,
    16-bit, transparency)."""
    if not data:
        raise ImageRejected("empty_image", "the image is empty (0 bytes)")
    if len(data) > limits.max_bytes:
        raise ImageRejected("image_too_large", f"{len(data)} bytes exceed the limit of {limits.max_bytes} per image")
    try:
        image = Image.open(io.BytesIO(data), formats=FORMATS)
    except Image.DecompressionBombError as exc:
        raise ImageRejected("image_too_large", f"over the pixel limit ({exc})") from None
    except UnidentifiedImageError:
        raise ImageRejected("not_an_image", f"not a {FORMAT_NAMES} image") from None
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        raise ImageRejected("corrupt_image", f"unreadable image header: {exc}") from None
    with image:
        width, height = image.size
        if width * height > limits.max_pixels:
            raise ImageRejected(
                "image_too_large", f"{width}x{height} = {width * height} pixels exceed the limit of {limits.max_pixels}"
            )
        if width < 1 or height < 1:
            raise ImageRejected("corrupt_image", f"the image has no pixels ({width}x{height})")
        warnings: list[str] = []
        frames = getattr(image, "n_frames", 1)
        if frames > 1:
            warnings.append(f"animated image: the first of its {frames} frames is used")
        rgb = _to_rgb(_loaded(image, warnings), warnings)
        pixels = np.array(rgb, dtype=np.uint8)  # (h, w, 3), copied before the file is closed
    return DecodedImage(pixels=pixels, format=image.format or "", warnings=tuple(warnings))


def _loaded(image: Image.Image, warnings: list[str]) -> Image.Image:
    """Decode the pixels (PIL opens lazily), upright by the EXIF orientation tag. PIL raises many exception types
    for damaged files (OSError for truncation, SyntaxError and ValueError for broken chunks, zlib errors for bad
    deflate streams): every one of them is the file's fault, so each becomes a 422."""
    try:
        image.load()
    except MemoryError:
        raise
    except Exception as exc:  # noqa: BLE001 (see the docstring)
        raise ImageRejected("corrupt_image", f"truncated or corrupt {image.format or ''} data: {exc}") from None
    try:
        orientation = image.getexif().get(EXIF_ORIENTATION, 1)
        if orientation in (1, None):
            return image
        upright = ImageOps.exif_transpose(image)
    except MemoryError:
        raise
    except Exception:  # noqa: BLE001 (a malformed EXIF block leaves the pixels as they are stored)
        warnings.append("the EXIF orientation tag is unreadable: the pixels are used as stored")
        return image
    warnings.append(f"turned upright by its EXIF orientation ({orientation})")
    return image if upright is None else upright


def _to_rgb(image: Image.Image, warnings: list[str]) -> Image.Image:
    """RGB for the modes that convert without guessing; ImageRejected for the rest."""
    mode = image.mode
    if mode == "RGB":
        return image
    if mode in _REFUSED_MODES:
        raise ImageRejected("unsupported_mode", f"mode {mode}: {_REFUSED_MODES[mode]}")
    if mode == "P":
        image = image.convert("RGBA" if "transparency" in image.info else "RGB")
        mode = image.mode
        if mode == "RGB":
            return image
    if mode in ("RGBA", "LA", "PA", "RGBa", "La"):
        alpha = image.getchannel("A")
        if alpha.getextrema() != _OPAQUE:
            raise ImageRejected(
                "unsupported_mode",
                f"mode {mode}: the image has transparent pixels, which the regressor never saw; flatten it onto the "
                "background you want first",
            )
        warnings.append(f"mode {mode}: the alpha channel (fully opaque) is dropped")
        return image.convert("RGB")
    if mode in _CONVERTED_MODES:
        if _CONVERTED_MODES[mode]:
            warnings.append(_CONVERTED_MODES[mode])
        return image.convert("RGB")
    raise ImageRejected("unsupported_mode", f"mode {mode}: not supported; send 8-bit RGB")


def model_input(image: DecodedImage, height: int, width: int) -> tuple[np.ndarray, list[str]]:
    """(3, height, width) float32 in [0, 1]: the image resized as in training (lens_core.localizer.resize_image:
    bilinear, antialiased, on float channels), and a warning when that stretches it (another aspect ratio)."""
    warning = aspect_warning(image.height, image.width, (height, width))
    return resize_image(image.pixels, (height, width)), [] if warning is None else [warning]
