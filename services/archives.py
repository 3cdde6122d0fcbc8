"""Scene archives (zip or tar, any compression): safety checks, scene format detection and safe extraction.

Checks run before an archive is accepted and again while a worker extracts it: no absolute paths, no `..`
segments, no links or device files, a member count limit, a total uncompressed size limit and a per-member
compression ratio limit (decompression bombs) and one on the whole archive, a pixel limit on every image
header, a size limit on every array of a `.npy` or `.npz` member read from its header (an `.npz` is a zip
itself: its arrays count towards the total as they expand), and one path per member (no duplicate names, no
file that is also a folder). Format detection reads member names only, with the same rules as the
`lens_core.datasets` readers' `detect` functions.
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

import numpy as np
from PIL import Image

ArchiveKind = Literal["zip", "tar"]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".gif")
_DRIVE = re.compile(r"^[A-Za-z]:")
_IGNORED_PARTS = ("__MACOSX",)
_SMALL_MEMBER_BYTES = 1024 * 1024
"""Members below this size are not held to the compression ratio limit (tiny files compress arbitrarily well)."""
_COPY_CHUNK = 1024 * 1024
ARRAY_SUFFIXES = (".npy", ".npz")
_NPY_HEADER_BYTES = 64 * 1024
"""Longest `.npy` header read (numpy's own default cap is 10,000 bytes)."""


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
    max_array_bytes: int = 1024**3
    """Largest array in a `.npy` member or inside an `.npz` member, from its header's shape and dtype."""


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
    try:  # tar first: a tar whose last member is a zip (an .npz) also ends in a zip's central directory
        is_tar = tarfile.is_tarfile(source)
    except (OSError, tarfile.TarError, EOFError):
        is_tar = False
    if not isinstance(source, (str, Path)):
        source.seek(0)
    if is_tar:
        return "tar"
    is_zip = zipfile.is_zipfile(source)
    if not isinstance(source, (str, Path)):
        source.seek(0)
    if is_zip:
        return "zip"
    raise NotAnArchiveError("not a zip or tar archive")


def _archive_bytes(source: ArchiveSource) -> int:
    if isinstance(source, (str, Path)):
        return Path(source).stat().st_size
    size = source.seek(0, 2)
    source.seek(0)
    return size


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


def _checked(name: str) -> bool:
    """Whether a member's content is checked beyond its size: images (pixel count) and arrays (shape, dtype)."""
    return not _ignored(name) and (_is_image(name) or name.lower().endswith(ARRAY_SUFFIXES))


def _check_member(member: BinaryIO, name: str, limits: ArchiveLimits, budget: _Budget) -> None:
    if _is_image(name):
        check_image_header(member, name, limits.max_image_pixels)
    else:
        check_array_member(member, name, limits, budget)


def _is_image(name: str) -> bool:
    return name.lower().endswith(IMAGE_SUFFIXES)


def _ignored(name: str) -> bool:
    parts = name.split("/")
    return any(part in _IGNORED_PARTS for part in parts) or parts[-1].startswith("._")


class _MemberPaths:
    """The paths of the files seen so far: a second member with the same name, or a file that is also another
    member's folder (`a` and `a/b`), would overwrite or fail to extract, so both are refused."""

    def __init__(self) -> None:
        self.files: set[str] = set()
        self.folders: set[str] = set()

    def add(self, name: str, original: str) -> None:
        if name in self.files:
            raise UnsafeArchiveError("duplicate member name", original)
        if name in self.folders:
            raise UnsafeArchiveError("a file with the path of another member's folder", original)
        parts = name.split("/")
        for depth in range(1, len(parts)):
            folder = "/".join(parts[:depth])
            if folder in self.files:
                raise UnsafeArchiveError(f"its folder {folder!r} is also a file member", original)
            self.folders.add(folder)
        self.files.add(name)


def _npy_header(fileobj: BinaryIO, name: str) -> tuple[tuple[int, ...], np.dtype]:
    """(shape, dtype) from the header of the `.npy` stream `fileobj`, read without its data."""
    try:
        version = np.lib.format.read_magic(fileobj)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(fileobj, max_header_size=_NPY_HEADER_BYTES)
        elif version in ((2, 0), (3, 0)):
            shape, _, dtype = np.lib.format.read_array_header_2_0(fileobj, max_header_size=_NPY_HEADER_BYTES)
        else:
            raise UnsafeArchiveError(f"unknown .npy format version {version}", name)
    except ValueError as exc:
        raise UnsafeArchiveError(f"not a readable .npy array ({exc})", name) from None
    return tuple(shape), dtype


def check_array(fileobj: BinaryIO, name: str, limits: ArchiveLimits) -> int:
    """Check the `.npy` stream `fileobj` from its header: no object dtype (loading one needs pickle) and at most
    `limits.max_array_bytes`; returns the array's size in bytes."""
    shape, dtype = _npy_header(fileobj, name)
    if dtype.hasobject:
        raise UnsafeArchiveError("array of Python objects (loading it would need pickle)", name)
    count = 1
    for extent in shape:
        count *= extent
    size = count * dtype.itemsize
    if size > limits.max_array_bytes:
        raise ArchiveTooLargeError(f"array of shape {shape} and dtype {dtype} is {size} bytes, limit "
                                   f"{limits.max_array_bytes}", name)
    return size


def check_array_member(fileobj: BinaryIO, name: str, limits: ArchiveLimits, budget: _Budget) -> None:
    """Check a `.npy` member, or each array of an `.npz` member (a zip of `.npy` files, whose expanded sizes
    count towards the archive's total), before anything loads it."""
    if name.lower().endswith(".npy"):
        check_array(fileobj, name, limits)
        return
    try:
        with zipfile.ZipFile(fileobj) as arrays:
            for info in arrays.infolist():
                inner = f"{name}/{info.filename}"
                budget.add_bytes(info.file_size, inner)
                _check_ratio(info, inner, limits)
                with arrays.open(info) as array:
                    if check_array(array, inner, limits) > info.file_size:
                        raise UnsafeArchiveError("array header claims more data than the member holds", inner)
    except (zipfile.BadZipFile, EOFError) as exc:
        raise UnsafeArchiveError(f"not a readable .npz file ({exc})", name) from None


def _check_ratio(info: zipfile.ZipInfo, name: str, limits: ArchiveLimits) -> None:
    if info.file_size > _SMALL_MEMBER_BYTES and info.file_size > limits.max_compression_ratio * max(
            info.compress_size, 1):
        raise ArchiveTooLargeError(
            f"compression ratio {info.file_size / max(info.compress_size, 1):.0f} exceeds "
            f"{limits.max_compression_ratio:.0f} (decompression bomb?)",
            name,
        )


class _Budget:
    """Counts members and bytes against the limits."""

    def __init__(self, limits: ArchiveLimits) -> None:
        self.limits = limits
        self.members = 0
        self.bytes = 0
        self.paths = _MemberPaths()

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
        _check_ratio(info, info.filename, budget.limits)
        budget.paths.add(name, info.filename)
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
        budget.paths.add(name, info.name)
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
                    if _checked(name):
                        with archive.open(info) as member:
                            _check_member(member, name, limits, budget)
        else:
            with _open_tar(source) as archive:
                for name, info in _tar_members(archive, budget):
                    files.append(name)
                    member = archive.extractfile(info) if _checked(name) else None
                    if member is not None:
                        with member:
                            _check_member(member, name, limits, budget)
    except (zipfile.BadZipFile, tarfile.TarError, EOFError, OSError) as exc:
        raise NotAnArchiveError(f"corrupt {kind} archive: {exc}") from None
    packed = _archive_bytes(source)
    if budget.bytes > _SMALL_MEMBER_BYTES and budget.bytes > limits.max_compression_ratio * max(packed, 1):
        raise ArchiveTooLargeError(f"{budget.bytes} bytes once extracted from {packed}: a compression ratio of "
                                   f"{budget.bytes / max(packed, 1):.0f} over the whole archive exceeds "
                                   f"{limits.max_compression_ratio:.0f} (decompression bomb?)")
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
    if _checked(name):
        with target.open("rb") as written_member:
            _check_member(written_member, name, limits, written)
