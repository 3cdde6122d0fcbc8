"""Builders of scene archives for the tests: real 7-Scenes frames, and hostile archives of every kind."""

from __future__ import annotations

import io
import tarfile
import zipfile
from pathlib import Path

from PIL import Image

SEVEN_SCENES = "7scenes-redkitchen-subset"
SEVEN_SCENES_FILES = (
    "TrainSplit.txt",
    "TestSplit.txt",
    "camera-intrinsics.txt",
    "seq-01/frame-000000.color.png",
    "seq-01/frame-000000.pose.txt",
    "seq-01/frame-000001.color.png",
    "seq-01/frame-000001.pose.txt",
    "seq-02/frame-000000.color.png",
    "seq-02/frame-000000.pose.txt",
)
"""Three real frames: two train (seq-01), one test (seq-02)."""


def seven_scenes_files(shared_data: Path, folder: str = "kitchen") -> dict[str, bytes]:
    root = shared_data / SEVEN_SCENES
    return {f"{folder}/{name}" if folder else name: (root / name).read_bytes() for name in SEVEN_SCENES_FILES}


def zip_bytes(files: dict[str, bytes], compression: int = zipfile.ZIP_DEFLATED) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression) as archive:
        for name, data in files.items():
            archive.writestr(zipfile.ZipInfo(name), data, compress_type=compression)
    return buffer.getvalue()


def tar_bytes(files: dict[str, bytes], compression: str = "gz") -> bytes:
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode=f"w:{compression}" if compression else "w") as archive:
        for name, data in files.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            archive.addfile(info, io.BytesIO(data))
    return buffer.getvalue()


def tar_with_link(name: str, target: str, hard: bool = False) -> bytes:
    """A tar whose member `name` links to `target`, next to a valid scene marker."""
    buffer = io.BytesIO()
    with tarfile.open(fileobj=buffer, mode="w") as archive:
        marker = tarfile.TarInfo("scene/transforms.json")
        marker.size = 2
        archive.addfile(marker, io.BytesIO(b"{}"))
        link = tarfile.TarInfo(name)
        link.type = tarfile.LNKTYPE if hard else tarfile.SYMTYPE
        link.linkname = target
        archive.addfile(link)
    return buffer.getvalue()


def zip_with_symlink(name: str, target: str) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("scene/transforms.json", b"{}")
        info = zipfile.ZipInfo(name)
        info.create_system = 3  # Unix, so external_attr carries the mode
        info.external_attr = 0o120777 << 16  # S_IFLNK | rwxrwxrwx
        archive.writestr(info, target)
    return buffer.getvalue()


def png_bytes(width: int, height: int) -> bytes:
    buffer = io.BytesIO()
    Image.new("RGB", (width, height)).save(buffer, format="PNG")
    return buffer.getvalue()
