"""services.archives: format detection from member names, member checks, and safe extraction of real scenes."""

from __future__ import annotations

import io
import zipfile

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
