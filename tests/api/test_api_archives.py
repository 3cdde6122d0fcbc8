"""services.archives: format detection from member names, member checks, and safe extraction of real scenes."""

from __future__ import annotations

import io
import warnings
import zipfile

import numpy as np
import pytest
from scene_archives import png_bytes, seven_scenes_files, tar_bytes, tar_with_link, zip_bytes

from lens_core.datasets import detect_format, load_scene
from services.archives import (
    SCENE_FORMATS,
    ArchiveLimits,
    ArchiveTooLargeError,
    ImageTooLargeError,
    UnknownSceneFormatError,
    UnsafeArchiveError,
    check_member_name,
    detect_scene_format,
    inspect_archive,
    safe_extract,
)


@pytest.mark.parametrize(
    "names, expected",
    [
        (["TrainSplit.txt", "seq-01/frame-000000.color.png"], ("7scenes", "")),
        (["kitchen/TestSplit.txt", "kitchen/seq-02/frame-000000.pose.txt"], ("7scenes", "kitchen")),
        (["KingsCollege/dataset_train.txt", "KingsCollege/seq1/frame00001.png"], ("cambridge", "KingsCollege")),
        (["garden/sparse/0/cameras.bin", "garden/sparse/0/images.bin", "garden/images/a.jpg"], ("colmap", "garden")),
        (["sparse/cameras.txt", "sparse/images.txt"], ("colmap", "")),
        (["lego/transforms_train.json", "lego/transforms_test.json"], ("blender", "lego")),
        (["poster/transforms.json", "poster/images/frame_00001.png"], ("nerfstudio", "poster")),
        (["fern/poses_bounds.npy", "fern/images/IMG_4026.JPG"], ("llff", "fern")),
        (["data/tiny_nerf_data.npz"], ("tiny_nerf", "data/tiny_nerf_data.npz")),
        # The shallowest scene wins: a stray transforms.json deeper down does not.
        (["scene/poses_bounds.npy", "scene/extra/deeper/transforms.json"], ("llff", "scene")),
        # Same depth: the more specific layout first (7-Scenes before nerfstudio).
        (["TrainSplit.txt", "seq-01/x.png", "transforms.json"], ("7scenes", "")),
        # A split file without any seq- folder is not 7-Scenes.
        (["TrainSplit.txt", "transforms.json"], ("nerfstudio", "")),
        # macOS resource forks are ignored.
        (["__MACOSX/scene/._transforms.json", "scene/transforms.json"], ("nerfstudio", "scene")),
    ],
)
def test_detect_scene_format(names, expected):
    assert detect_scene_format(names) == expected


def test_unknown_format():
    with pytest.raises(UnknownSceneFormatError, match="no scene in any supported format"):
        detect_scene_format(["README.md", "images/a.png", "__MACOSX/x.npz"])


def test_formats_match_lens_core_reader_names():
    # Every reader lens_core has so far must be one we detect, under the same name.
    import importlib

    from lens_core.datasets import READER_MODULES

    for module_name in READER_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError:
            continue  # a reader another issue has not delivered yet
        assert module.FORMAT in SCENE_FORMATS, module_name


@pytest.mark.parametrize(
    "name, normalised",
    [("./scene/a.png", "scene/a.png"), ("scene//a.png", "scene/a.png"), ("scene/dir/", "scene/dir")],
)
def test_member_names_are_normalised(name, normalised):
    assert check_member_name(name) == normalised


@pytest.mark.parametrize(
    "name", ["/etc/passwd", "../x", "a/../../x", "C:/x", "\\\\server\\share", "a\\..\\b", "a\x00b"]
)
def test_unsafe_member_names(name):
    with pytest.raises(UnsafeArchiveError):
        check_member_name(name)


def test_inspect_real_seven_scenes_tar(shared_data):
    data = tar_bytes(seven_scenes_files(shared_data), compression="xz")
    summary = inspect_archive(io.BytesIO(data))
    assert (summary.kind, summary.scene_format, summary.scene_root) == ("tar", "7scenes", "kitchen")
    assert summary.member_count == 9
    assert summary.uncompressed_bytes == sum(len(v) for v in seven_scenes_files(shared_data).values())


def test_safe_extract_gives_a_folder_lens_core_reads(shared_data, tmp_path):
    archive = tmp_path / "kitchen.zip"
    archive.write_bytes(zip_bytes(seven_scenes_files(shared_data)))
    root = safe_extract(archive, tmp_path / "out")
    assert root == (tmp_path / "out" / "kitchen").resolve()
    assert detect_format(root) == "7scenes"
    scene = load_scene(root)
    # seq-01 is the train sequence (2 frames here), seq-02 the test one (1 frame).
    assert len(scene) == 3
    assert list(scene.split) == ["train", "train", "test"]


def test_safe_extract_refuses_links_and_non_empty_folders(tmp_path):
    archive = tmp_path / "bad.tar"
    archive.write_bytes(tar_with_link("scene/link", "/etc/passwd"))
    with pytest.raises(UnsafeArchiveError):
        safe_extract(archive, tmp_path / "out")
    assert not (tmp_path / "out" / "scene" / "link").exists()
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(ValueError, match="must be empty"):
        safe_extract(archive, tmp_path / "full")


def test_safe_extract_counts_real_bytes_not_headers(tmp_path):
    # A zip member whose header under-states its size: extraction must stop on the bytes it writes.
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr("scene/transforms.json", b"{}")
        archive.writestr("scene/blob.bin", b"\1" * 5000)
    limits = ArchiveLimits(max_uncompressed_bytes=4096)
    with pytest.raises(ArchiveTooLargeError):
        safe_extract(io.BytesIO(buffer.getvalue()), tmp_path / "out", limits)


def test_image_pixel_limit():
    data = zip_bytes({"scene/transforms.json": b"{}", "scene/a.png": png_bytes(100, 50)})
    # 100 x 50 = 5000 pixels: exactly at a 5000 limit passes, one below fails.
    assert inspect_archive(io.BytesIO(data), ArchiveLimits(max_image_pixels=5000)).scene_format == "nerfstudio"
    with pytest.raises(ImageTooLargeError, match="100x50 = 5000 pixels"):
        inspect_archive(io.BytesIO(data), ArchiveLimits(max_image_pixels=4999))


def _npz(arrays: dict[str, np.ndarray], compressed: bool = False) -> bytes:
    buffer = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buffer, **arrays)
    return buffer.getvalue()


def _npy(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=True)
    return buffer.getvalue()


def test_array_size_limit_reads_the_header():
    # A (100, 100) float64 array is 100 * 100 * 8 = 80,000 bytes: a limit of 80,000 passes, 79,999 refuses.
    data = zip_bytes({"scene/transforms.json": b"{}", "scene/depth.npz": _npz({"d": np.ones((100, 100))})},
                     compression=zipfile.ZIP_STORED)
    assert inspect_archive(io.BytesIO(data), ArchiveLimits(max_array_bytes=80_000)).scene_format == "nerfstudio"
    with pytest.raises(ArchiveTooLargeError, match=r"scene/depth.npz/d.npy: array of shape \(100, 100\) and "
                                                    r"dtype float64 is 80000 bytes, limit 79999"):
        inspect_archive(io.BytesIO(data), ArchiveLimits(max_array_bytes=79_999))
    npy = zip_bytes({"scene/transforms.json": b"{}", "scene/poses.npy": _npy(np.ones((100, 100)))})
    with pytest.raises(ArchiveTooLargeError, match="scene/poses.npy: array of shape"):
        inspect_archive(io.BytesIO(npy), ArchiveLimits(max_array_bytes=79_999))


def test_npz_of_compressed_zeros_stored_in_the_archive_is_a_bomb():
    # The archive stores the .npz as it is (no compression at this level, ratio 1), but the .npz deflates a
    # (1024, 1024, 3) float32 array of zeros: 12 MiB = 12,582,912 bytes in about 12 KiB, a ratio near 1000,
    # over 200. Its expanded size also counts towards the archive's total.
    bomb = _npz({"images": np.zeros((1024, 1024, 3), np.float32)}, compressed=True)
    data = zip_bytes({"data/tiny_nerf_data.npz": bomb}, compression=zipfile.ZIP_STORED)
    with pytest.raises(ArchiveTooLargeError, match=r"data/tiny_nerf_data.npz/images.npy: compression ratio"):
        inspect_archive(io.BytesIO(data))
    with pytest.raises(ArchiveTooLargeError, match="uncompressed size exceeds 4194304 bytes"):
        inspect_archive(io.BytesIO(data), ArchiveLimits(max_uncompressed_bytes=4 * 1024**2,
                                                        max_compression_ratio=10_000))


def test_object_arrays_and_lying_headers_are_refused():
    objects = zip_bytes({"scene/transforms.json": b"{}", "scene/x.npy": _npy(np.array([{"a": 1}], dtype=object))})
    with pytest.raises(UnsafeArchiveError, match="scene/x.npy: array of Python objects"):
        inspect_archive(io.BytesIO(objects))
    # An .npz member whose header claims (1000000,) float64 = 8,000,000 bytes while it holds 128 + 8 bytes.
    header = np.lib.format.header_data_from_array_1_0(np.ones(1))
    header["shape"] = (1_000_000,)
    fake = io.BytesIO()
    np.lib.format.write_array_header_1_0(fake, header)
    fake.write(np.ones(1).tobytes())
    inner = io.BytesIO()
    with zipfile.ZipFile(inner, "w") as npz:
        npz.writestr("big.npy", fake.getvalue())
    lying = zip_bytes({"scene/transforms.json": b"{}", "scene/a.npz": inner.getvalue()})
    with pytest.raises(UnsafeArchiveError, match="scene/a.npz/big.npy: array header claims more data"):
        inspect_archive(io.BytesIO(lying))
    garbage = zip_bytes({"scene/transforms.json": b"{}", "scene/b.npy": b"not numpy"})
    with pytest.raises(UnsafeArchiveError, match="scene/b.npy: not a readable .npy array"):
        inspect_archive(io.BytesIO(garbage))


def _zip_entries(entries: list[tuple[str, bytes]]) -> bytes:
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # zipfile warns about the duplicate name it is asked to write
        with zipfile.ZipFile(buffer, "w") as archive:
            for name, data in entries:
                archive.writestr(name, data)
    return buffer.getvalue()


@pytest.mark.parametrize(
    "entries, problem",
    [
        ([("scene/transforms.json", b"{}"), ("scene/transforms.json", b"[]")],
         "scene/transforms.json: duplicate member name"),
        ([("scene/transforms.json", b"{}"), ("scene/a", b"x"), ("scene/a/b", b"y")],
         "scene/a/b: its folder 'scene/a' is also a file member"),
        ([("scene/transforms.json", b"{}"), ("scene/a/b", b"y"), ("scene/a", b"x")],
         "scene/a: a file with the path of another member's folder"),
    ],
    ids=["duplicate", "file-then-folder", "folder-then-file"],
)
def test_one_path_per_member(entries, problem, tmp_path):
    data = _zip_entries(entries)
    with pytest.raises(UnsafeArchiveError) as refused:
        inspect_archive(io.BytesIO(data))
    assert str(refused.value) == problem
    with pytest.raises(UnsafeArchiveError):  # a worker refuses it too, rather than failing half-way
        safe_extract(io.BytesIO(data), tmp_path / "out")


def test_tar_ending_in_an_npz_is_a_tar():
    # A zip's end-of-central-directory record is the last 22 bytes of an .npz; a tar holding one as its last
    # member (before the tar's zero padding) used to be taken for a zip.
    arrays = {"images": np.random.default_rng(0).random((2, 8, 8, 3)).astype(np.float32),
              "poses": np.tile(np.eye(4, dtype=np.float32), (2, 1, 1)), "focal": np.array(10.0)}
    data = tar_bytes({"data/tiny_nerf_data.npz": _npz(arrays)}, compression="")
    summary = inspect_archive(io.BytesIO(data))
    assert (summary.kind, summary.scene_format, summary.scene_root) == ("tar", "tiny_nerf", "data/tiny_nerf_data.npz")


def test_whole_archive_compression_ratio():
    # Three members of exactly 1 MiB of zeros: each is at the small-member size, so no member is held to the
    # ratio, but together 3 MiB = 3,145,728 bytes come from a zip of about 3 x 1 KiB: a ratio over 200.
    data = zip_bytes({"scene/transforms.json": b"{}", **{f"scene/z{i}.bin": b"\0" * 1024**2 for i in range(3)}})
    assert len(data) * 200 < 3 * 1024**2
    with pytest.raises(ArchiveTooLargeError, match="over the whole archive exceeds 200"):
        inspect_archive(io.BytesIO(data))
