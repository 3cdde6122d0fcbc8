"""The reconciler's garbage collection (step 6), in this process against a real local object store and a SQLite
job store: stored objects of a scene with no row and `.tmp-*` partial writes older than LENS_GC_GRACE_S go, recent
ones and live scenes stay, and this machine's cached copy of a deleted scene is dropped."""

from __future__ import annotations

import os
import time
from datetime import timedelta

import pytest
from faultfarm import RedisProcess

from services.db import Database, Scene, utcnow
from services.storage import LocalStore
from workers.files import LocalFiles
from workers.reconciler import Reconciler
from workers.settings import WorkerSettings

GRACE_S = 3600.0


@pytest.fixture(scope="module")
def redis_server(tmp_path_factory):
    server = RedisProcess(tmp_path_factory.mktemp("gc-redis"))
    yield server
    server.stop()


def age(path, seconds: float) -> None:
    then = time.time() - seconds
    os.utime(path, (then, then))


def test_orphaned_uploads_and_stale_partial_writes_are_removed(tmp_path, redis_server):
    settings = WorkerSettings(data_dir=tmp_path, database_url=f"sqlite:///{tmp_path / 'lens.db'}",
                              storage_url=(tmp_path / "storage").as_uri(), broker_url=redis_server.url,
                              gc_grace_s=GRACE_S, gc_interval_s=600)
    db = Database(settings.resolved_database_url)
    db.migrate()
    store = LocalStore(tmp_path / "storage")
    with db.session() as session:
        live = Scene(name="live", format="tiny_nerf", archive_key="", archive_kind="zip", archive_bytes=1,
                     archive_members=1)
        session.add(live)
        session.flush()
        live_id = live.id
    # An old upload with a row, an old one without (its API died before the row), a fresh one without (its
    # upload may still be writing the row), and partial writes of killed writers, old and fresh.
    for scene_id in (live_id, "orphan", "fresh-orphan"):
        store.put_bytes(f"scenes/{scene_id}/archive.zip", b"zip")
        store.put_bytes(f"scenes/{scene_id}/manifest.json", b"{}")
    for scene_id in (live_id, "orphan"):
        for name in ("archive.zip", "manifest.json"):
            age(tmp_path / "storage" / "scenes" / scene_id / name, 2 * GRACE_S)
    old_tmp = tmp_path / "storage" / "scenes" / live_id / ".tmp-killed"
    fresh_tmp = tmp_path / "storage" / "jobs" / "j1" / ".tmp-writing"
    fresh_tmp.parent.mkdir(parents=True)
    old_tmp.write_bytes(b"partial")
    fresh_tmp.write_bytes(b"partial")
    age(old_tmp, GRACE_S + 60)
    # This machine's cache holds the live scene and a scene deleted since.
    files = LocalFiles(store, settings.resolved_cache_dir, settings.archive_limits)
    for scene_id in (live_id, "deleted"):
        folder = files.scenes_root / scene_id
        (folder / "tree").mkdir(parents=True)
        (folder / "scene.json").write_text('{"root": "", "bytes": 0}')

    reconciler = Reconciler(settings)
    try:
        now = utcnow()
        report = reconciler.run_once(now=now)
        assert report.orphaned_scenes == ["orphan"]
        assert report.stale_temp_files == [f"scenes/{live_id}/.tmp-killed"]
        assert report.dropped_cached_scenes == ["deleted"]
        # Not again before LENS_GC_INTERVAL_S: the next pass within 600 s collects nothing.
        assert reconciler.run_once(now=now + timedelta(seconds=10)).orphaned_scenes == []
        assert reconciler.last_gc == now
    finally:
        reconciler.close()
        db.dispose()
    assert [info.key for info in store.list("scenes/")] == sorted(
        [f"scenes/{live_id}/archive.zip", f"scenes/{live_id}/manifest.json", "scenes/fresh-orphan/archive.zip",
         "scenes/fresh-orphan/manifest.json"])
    assert not old_tmp.exists() and fresh_tmp.exists()
    assert sorted(scene.scene_id for scene in files.cached_scenes()) == [live_id]
