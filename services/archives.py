"""Scene archives (zip or tar, any compression): safety checks, scene format detection and safe extraction.

Checks run before an archive is accepted and again while a worker extracts it: no absolute paths, no `..`
segments, no links or device files, a member count limit, a total uncompressed size limit and a per-member
compression ratio limit (decompression bombs), and a pixel limit on every image header. Format detection reads
member names only, with the same rules as the `lens_core.datasets` readers' `detect` functions.
"""

from __future__ import annotations

import posixpath
import re
import stat
import tarfile
import warnings
import zipfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Literal

from PIL import Image

ArchiveKind = Literal["zip", "tar"]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".gif")
_DRIVE = re.compile(r"^[A-Za-z]:")
_IGNORED_PARTS = ("__MACOSX",)
_SMALL_MEMBER_BYTES = 1024 * 1024
"""Members below this size are not held to the compression ratio limit (tiny files compress arbitrarily well)."""
_COPY_CHUNK = 1024 * 1024


@dataclass(frozen=True)
class ArchiveLimits:
    """Limits an archive must respect to be accepted or extracted."""

    max_members: int = 200_000
    """Most members (files, folders) in the archive."""
    max_uncompressed_bytes: int = 32 * 1024**3
    """Largest total size of the members once extracted."""
    max_compression_ratio: float = 200.0
    """Largest uncompressed / compressed size of one zip member above 1 MiB."""
    max_image_pixels: int = 50_000_000
    """Largest width x height of an image member."""


class ArchiveError(ValueError):
    """An archive is refused. `code` is a stable machine name, `too_large` tells 413 from 422."""

    code = "bad_archive"
    too_large = False

    def __init__(self, problem: str, member: str | None = None) -> None:
        self.problem = problem
        self.member = member
        super().__init__(f"{member}: {problem}" if member else problem)


class NotAnArchiveError(ArchiveError):
    code = "not_an_archive"


class UnsafeArchiveError(ArchiveError):
    code = "unsafe_archive"


class ArchiveTooLargeError(ArchiveError):
    code = "archive_too_large"
    too_large = True


class ImageTooLargeError(ArchiveError):
    code = "image_too_large"
    too_large = True


class BadImageError(ArchiveError):
    code = "bad_image"


class UnknownSceneFormatError(ArchiveError):
    code = "unknown_scene_format"


@dataclass(frozen=True)
class ArchiveSummary:
    """What an accepted archive holds."""

    kind: ArchiveKind
    """Container: zip or tar (tar possibly gzip/bzip2/xz-compressed)."""
    files: tuple[str, ...]
    """Regular file members, normalised (no leading `./`)."""
    member_count: int
    """All members, folders included."""
    uncompressed_bytes: int
    """Total size of the files once extracted."""
    scene_format: str
    """Detected scene format (a `lens_core.datasets` reader's FORMAT)."""
    scene_root: str
    """Path of the scene inside the archive ("" for the top level; a file for tiny_nerf)."""


ArchiveSource = str | Path | BinaryIO
"""An archive on disk, or a seekable binary file holding one."""


def archive_kind(source: ArchiveSource) -> ArchiveKind:
    """zip or tar, from the content; NotAnArchiveError otherwise."""
    if not isinstance(source, (str, Path)):
        source.seek(0)
    is_zip = zipfile.is_zipfile(source)
    if not isinstance(source, (str, Path)):
        source.seek(0)
    if is_zip:
        return "zip"
    try:
        is_tar = tarfile.is_tarfile(source)
    except (OSError, tarfile.TarError, EOFError):
        is_tar = False
    if not isinstance(source, (str, Path)):
        source.seek(0)
    if is_tar:
        return "tar"
    raise NotAnArchiveError("not a zip or tar archive")


def _open_zip(source: ArchiveSource) -> zipfile.ZipFile:
    return zipfile.ZipFile(source)


def _open_tar(source: ArchiveSource) -> tarfile.TarFile:
    if isinstance(source, (str, Path)):
        return tarfile.open(source, "r:*")
    return tarfile.open(fileobj=source, mode="r:*")


def check_member_name(name: str) -> str:
    """`name` normalised (no leading `./`, no trailing `/`), or UnsafeArchiveError."""
    if "\x00" in name:
        raise UnsafeArchiveError("NUL character in member name", name)
    if name.startswith(("/", "\\")) or _DRIVE.match(name):
        raise UnsafeArchiveError("absolute path", name)
    if "\\" in name:
        raise UnsafeArchiveError("backslash in member name", name)
    parts = [part for part in name.split("/") if part not in ("", ".")]
    if ".." in parts:
        raise UnsafeArchiveError("'..' in member path", name)
    return "/".join(parts)


def check_image_header(fileobj: BinaryIO, name: str, max_pixels: int) -> tuple[int, int]:
    """(width, height) from an image's header, without decoding it; ImageTooLargeError above `max_pixels`."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(fileobj) as img:
                width, height = img.size
    except Image.DecompressionBombError as exc:
        raise ImageTooLargeError(f"image over the pixel limit ({exc})", name) from None
    except (OSError, SyntaxError, ValueError) as exc:
        raise BadImageError(f"unreadable image header: {exc}", name) from None
    if width * height > max_pixels:
        raise ImageTooLargeError(f"image is {width}x{height} = {width * height} pixels, limit {max_pixels}", name)
    return width, height


def _is_image(name: str) -> bool:
    return name.lower().endswith(IMAGE_SUFFIXES)


def _ignored(name: str) -> bool:
    parts = name.split("/")
    return any(part in _IGNORED_PARTS for part in parts) or parts[-1].startswith("._")


class _Budget:
    """Counts members and bytes against the limits."""

    def __init__(self, limits: ArchiveLimits) -> None:
        self.limits = limits
        self.members = 0
        self.bytes = 0

    def add_member(self, name: str) -> None:
        self.members += 1
        if self.members > self.limits.max_members:
            raise ArchiveTooLargeError(f"more than {self.limits.max_members} members")

    def add_bytes(self, count: int, name: str) -> None:
        self.bytes += count
        if self.bytes > self.limits.max_uncompressed_bytes:
            raise ArchiveTooLargeError(
                f"uncompressed size exceeds {self.limits.max_uncompressed_bytes} bytes (decompression bomb?)", name
            )


def _zip_members(archive: zipfile.ZipFile, budget: _Budget) -> Iterator[tuple[str, zipfile.ZipInfo]]:
    """(normalised name, info) of each regular file of a zip, checked."""
    for info in archive.infolist():
        budget.add_member(info.filename)
        name = check_member_name(info.filename)
        mode = info.external_attr >> 16
        if stat.S_ISLNK(mode):
            raise UnsafeArchiveError("symbolic link", info.filename)
        if info.flag_bits & 0x1:
            raise UnsafeArchiveError("encrypted member", info.filename)
        if info.is_dir() or not name:
            continue
        budget.add_bytes(info.file_size, info.filename)
        ratio_limit = budget.limits.max_compression_ratio
        if info.file_size > _SMALL_MEMBER_BYTES and info.file_size > ratio_limit * max(info.compress_size, 1):
            raise ArchiveTooLargeError(
                f"compression ratio {info.file_size / max(info.compress_size, 1):.0f} exceeds {ratio_limit:.0f} "
                "(decompression bomb?)",
                info.filename,
            )
        yield name, info


def _tar_members(archive: tarfile.TarFile, budget: _Budget) -> Iterator[tuple[str, tarfile.TarInfo]]:
    """(normalised name, info) of each regular file of a tar, checked."""
    for info in archive:
        budget.add_member(info.name)
        name = check_member_name(info.name)
        if info.issym() or info.islnk():
            raise UnsafeArchiveError("link member", info.name)
        if info.isdir() or not name:
            continue
        if not info.isfile():
            raise UnsafeArchiveError("device, FIFO or other special member", info.name)
        budget.add_bytes(info.size, info.name)
        yield name, info


def inspect_archive(source: ArchiveSource, limits: ArchiveLimits = ArchiveLimits()) -> ArchiveSummary:
    """Check every member of the archive `source` and detect the scene format it holds."""
    kind = archive_kind(source)
    budget = _Budget(limits)
    files: list[str] = []
    try:
        if kind == "zip":
            with _open_zip(source) as archive:
                for name, info in _zip_members(archive, budget):
                    files.append(name)
                    if _is_image(name) and not _ignored(name):
                        with archive.open(info) as member:
                            check_image_header(member, name, limits.max_image_pixels)
        else:
            with _open_tar(source) as archive:
                for name, info in _tar_members(archive, budget):
                    files.append(name)
                    if _is_image(name) and not _ignored(name):
                        member = archive.extractfile(info)
                        if member is not None:
                            with member:
                                check_image_header(member, name, limits.max_image_pixels)
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError) as exc:
        raise NotAnArchiveError(f"corrupt {kind} archive: {exc}") from None
    scene_format, scene_root = detect_scene_format(files)
    return ArchiveSummary(kind, tuple(files), budget.members, budget.bytes, scene_format, scene_root)


def _parent(name: str) -> str:
    return posixpath.dirname(name)


def _colmap_root(folder: str) -> str:
    for tail in ("sparse/0", "sparse"):
        if folder == tail:
            return ""
        if folder.endswith("/" + tail):
            return folder[: -len(tail) - 1]
    return folder


def _candidates(files: list[str]) -> Iterator[tuple[int, str, str]]:
    """(rule rank, format, scene root) for every marker file in `files`."""
    seq_folders = [_parent(name) for name in files if posixpath.basename(_parent(name)).startswith("seq-")]
    folders_with_seq = {_parent(folder) for folder in seq_folders}
    for name in files:
        folder, base = _parent(name), posixpath.basename(name)
        if base in ("TrainSplit.txt", "TestSplit.txt") and folder in folders_with_seq:
            yield 0, "7scenes", folder
        elif base in ("dataset_train.txt", "dataset_test.txt"):
            yield 1, "cambridge", folder
        elif base in ("cameras.txt", "cameras.bin"):
            yield 2, "colmap", _colmap_root(folder)
        elif base == "transforms_train.json":
            yield 3, "blender", folder
        elif base == "transforms.json":
            yield 4, "nerfstudio", folder
        elif base == "poses_bounds.npy":
            yield 5, "llff", folder
        elif base.endswith(".npz"):
            yield 6, "tiny_nerf", name


SCENE_FORMATS = ("7scenes", "cambridge", "colmap", "blender", "nerfstudio", "llff", "tiny_nerf")
"""Formats detected here, in `lens_core.datasets.READER_MODULES` order."""


def detect_scene_format(names: Iterable[str]) -> tuple[str, str]:
    """(format, scene root) of the shallowest scene among member names; UnknownSceneFormatError if none."""
    files = [name for name in names if not _ignored(name)]

    def depth(root: str) -> int:
        return 0 if root == "" else root.count("/") + 1

    candidates = sorted(_candidates(files), key=lambda c: (depth(c[2]), c[0]))
    if not candidates:
        raise UnknownSceneFormatError(f"no scene in any supported format ({', '.join(SCENE_FORMATS)}) found")
    _, scene_format, root = candidates[0]
    return scene_format, root


def safe_extract(source: ArchiveSource, dest: str | Path, limits: ArchiveLimits = ArchiveLimits()) -> Path:
    """Extract the archive `source` into the empty folder `dest`, checking as it goes; the scene root there.

    Sizes are enforced on the bytes actually written, not on what the headers claim.
    """
    dest = Path(dest).resolve()
    dest.mkdir(parents=True, exist_ok=True)
    if any(dest.iterdir()):
        raise ValueError(f"{dest}: extraction folder must be empty")
    kind = archive_kind(source)
    budget, written, files = _Budget(limits), _Budget(limits), []
    if kind == "zip":
        with _open_zip(source) as archive:
            for name, info in _zip_members(archive, budget):
                with archive.open(info) as member:
                    _write_member(member, dest, name, written, limits)
                files.append(name)
    else:
        with _open_tar(source) as archive:
            for name, info in _tar_members(archive, budget):
                member = archive.extractfile(info)
                if member is None:
                    continue
                with member:
                    _write_member(member, dest, name, written, limits)
                files.append(name)
    _, root = detect_scene_format(files)
    return dest / root if root else dest


def _write_member(member: BinaryIO, dest: Path, name: str, written: _Budget, limits: ArchiveLimits) -> None:
    target = (dest / name).resolve()
    if not target.is_relative_to(dest):
        raise UnsafeArchiveError("resolves outside the extraction folder", name)
    target.parent.mkdir(parents=True, exist_ok=True)
    with target.open("xb") as out:
        while chunk := member.read(_COPY_CHUNK):
            written.add_bytes(len(chunk), name)
            out.write(chunk)
    if _is_image(name) and not _ignored(name):
        with target.open("rb") as image:
            check_image_header(image, name, limits.max_image_pixels)
