"""A worker machine's scene cache (workers/files.py): capped by LENS_SCENE_CACHE_MAX_BYTES with least recently used
scenes dropped first, a scene in use kept, deleted scenes dropped, and a cap below the archive limit refused at
start. Real archives in a real local object store; real files on disk."""

from __future__ import annotations

import io
import os
import time
import zipfile

import pytest
from pydantic import ValidationError

from services.archives import ArchiveLimits
from services.storage import LocalStore
from workers.files import LocalFiles
from workers.settings import WorkerSettings

MEMBER_BYTES = 100_000
"""Each test scene is one stored (uncompressed) member of this many bytes: its extracted size exactly."""


def scene_archive(seed: int) -> bytes:
    """A zip holding one nerfstudio-named scene: a `transforms.json` padded to 100,000 bytes (the cache counts the
    bytes on disk; no reader runs here)."""
    text = '{"frames": []}'
    body = (text + " " * (MEMBER_BYTES - len(text) - 1) + str(seed % 10)).encode()
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr("scene/transforms.json", body)
    return buffer.getvalue()


@pytest.fixture
def store(tmp_path) -> LocalStore:
    store = LocalStore(tmp_path / "storage")
    for index in range(4):
        store.put_bytes(f"scenes/s{index}/archive.zip", scene_archive(index))
    return store


def cache(store, tmp_path, max_bytes: int, min_idle_s: float = 0.0, existing=None) -> LocalFiles:
    return LocalFiles(store, tmp_path / "cache", ArchiveLimits(), max_scene_bytes=max_bytes, min_idle_s=min_idle_s,
                      existing_scenes=existing)


def cached(files: LocalFiles) -> list[str]:
    return sorted(scene.scene_id for scene in files.cached_scenes())


def use(files: LocalFiles, scene_id: str, at: float) -> None:
    """Use a scene at Unix time `at` (its marker's mtime is its last use)."""
    root = files.scene_root(scene_id, f"scenes/{scene_id}/archive.zip")
    assert (root / "transforms.json").stat().st_size == MEMBER_BYTES
    marker = files.scenes_root / scene_id / "scene.json"
    os.utime(marker, (at, at))


def test_the_least_recently_used_scene_is_dropped_past_the_cap(store, tmp_path):
    # Room for two scenes of 100,000 bytes (250,000 bytes), not three.
    files = cache(store, tmp_path, 250_000)
    now = time.time()
    use(files, "s0", now - 300)
    use(files, "s1", now - 200)
    assert cached(files) == ["s0", "s1"]
    assert [scene.size for scene in files.cached_scenes()] == [MEMBER_BYTES, MEMBER_BYTES]
    use(files, "s0", now - 100)  # s0 used again: s1 is now the least recently used
    use(files, "s2", now)
    assert cached(files) == ["s0", "s2"]
    # A dropped scene comes back (extracted again) when it is used.
    use(files, "s1", now + 1)
    assert cached(files) == ["s1", "s2"]
    assert not any((files.root / "tmp").iterdir())  # nothing left half-dropped


def test_a_scene_in_use_is_kept_even_past_the_cap(store, tmp_path):
    # Every scene was used within min_idle_s = 600 s: none is dropped, the cache goes over its cap (and says so).
    files = cache(store, tmp_path, 150_000, min_idle_s=600)
    use(files, "s0", time.time() - 10)
    use(files, "s1", time.time())
    assert cached(files) == ["s0", "s1"]
    # Once s0 has been idle for longer, the next extraction drops it.
    os.utime(files.scenes_root / "s0" / "scene.json", (time.time() - 601, time.time() - 601))
    use(files, "s2", time.time())
    assert cached(files) == ["s1", "s2"]


def test_deleted_scenes_are_dropped(store, tmp_path):
    live = {"s0", "s1", "s2", "s3"}
    files = cache(store, tmp_path, 10**9, existing=lambda ids: {scene_id for scene_id in ids if scene_id in live})
    for index in range(3):
        use(files, f"s{index}", time.time())
    live.discard("s1")  # the scene's row is deleted
    # Checked on the next extraction on this machine (and at every reconciler pass: drop_deleted_scenes).
    use(files, "s3", time.time())
    assert cached(files) == ["s0", "s2", "s3"]
    live.discard("s0")
    assert files.drop_deleted_scenes(lambda ids: {scene_id for scene_id in ids if scene_id in live}) == ["s0"]
    assert cached(files) == ["s2", "s3"]


def test_a_cap_below_the_archive_limit_is_refused_at_start():
    with pytest.raises(ValidationError, match="LENS_SCENE_CACHE_MAX_BYTES .* below LENS_MAX_ARCHIVE_UNCOMPRESSED"):
        WorkerSettings(scene_cache_max_bytes=1024**3, max_archive_uncompressed_bytes=2 * 1024**3)
    assert WorkerSettings().scene_cache_max_bytes == 2 * WorkerSettings().max_archive_uncompressed_bytes
