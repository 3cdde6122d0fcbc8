"""A worker machine's local copy of what it reads from object storage: scene archives (extracted), checkpoints,
rendered datasets.

Objects are mirrored under `<cache>/objects/<key>`; scenes are extracted under `<cache>/scenes/<scene id>/`.
Every entry is written beside its final place and renamed into it, so worker processes on one machine share the
cache without locks: a reader sees a complete entry or none, and two processes fetching the same entry at once
both succeed with the same content.

Extracted scenes are bounded (`LENS_SCENE_CACHE_MAX_BYTES`): each scene's marker records its extracted size and
its mtime is its last use; once a scene is extracted, the least recently used other scenes are dropped until the
cache is under the cap again (a scene used within `LENS_SCENE_CACHE_MIN_IDLE_S` is kept: a task may still be
reading it). Scenes
deleted from the job store are dropped too (`drop_deleted_scenes`): at every extraction on this machine and at
every reconciler pass of a worker consuming `cpu`. That is checked against the job store rather than told by a
broadcast, because a broadcast is lost by a worker that is down or a broker that restarts, while the job store
says which scenes still exist whenever it is asked.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from services.archives import ArchiveLimits, safe_extract
from services.storage import ObjectInfo, ObjectStore, validate_key

_SCENE_MARKER = "scene.json"
"""Inside a cached scene folder: where the scene root lies in the extracted tree."""
_TREE = "tree"


log = logging.getLogger("lens.worker.files")

ExistingScenes = Callable[[list[str]], set[str]]
"""Of some scene ids, those the job store still holds."""


@dataclass(frozen=True)
class CachedScene:
    """An extracted scene in the cache."""

    scene_id: str
    folder: Path
    size: int
    """Bytes of its extracted files."""
    last_used: float
    """Unix time of its last use (the marker's mtime)."""


def _tree_bytes(folder: Path) -> int:
    total = 0
    for path, _dirs, names in os.walk(folder):
        for name in names:
            try:
                total += os.lstat(os.path.join(path, name)).st_size
            except OSError:
                pass
    return total


class LocalFiles:
    """Fetches objects and scenes into `root`, once per machine; extracted scenes take at most
    `max_scene_bytes` (least recently used dropped first)."""

    def __init__(self, store: ObjectStore, root: Path, limits: ArchiveLimits, max_scene_bytes: int | None = None,
                 min_idle_s: float = 0.0, existing_scenes: ExistingScenes | None = None) -> None:
        self.store = store
        self.root = Path(root)
        self.limits = limits
        self.temp_root = self.root / "tmp"
        self.max_scene_bytes = max_scene_bytes
        self.min_idle_s = min_idle_s
        self.existing_scenes = existing_scenes

    def _temp_dir(self) -> Path:
        self.temp_root.mkdir(parents=True, exist_ok=True)
        return Path(tempfile.mkdtemp(prefix="fetch-", dir=self.temp_root))

    def path(self, key: str) -> Path:
        """Where the object `key` is (or will be) mirrored."""
        return self.root / "objects" / validate_key(key)

    def fetch(self, key: str) -> Path:
        """The local copy of the object `key`, downloaded (streamed) when missing."""
        target = self.path(key)
        if target.is_file():
            return target
        target.parent.mkdir(parents=True, exist_ok=True)
        partial = target.with_name(f".{target.name}.{uuid.uuid4().hex}.partial")
        try:
            with partial.open("wb") as out:
                for chunk in self.store.iter_chunks(key):
                    out.write(chunk)
            os.replace(partial, target)
        finally:
            partial.unlink(missing_ok=True)
        return target

    def fetch_all(self, keys: Iterable[str]) -> list[Path]:
        """Local copies of several objects, in order."""
        return [self.fetch(key) for key in keys]

    def fetch_prefix(self, prefix: str) -> Path:
        """Mirror every object under `prefix` (a folder key ending in `/`); the local folder."""
        for info in self.store.list(prefix):
            self.fetch(info.key)
        return self.path(prefix.rstrip("/"))

    @property
    def scenes_root(self) -> Path:
        return self.root / "scenes"

    def scene_root(self, scene_id: str, archive_key: str) -> Path:
        """The scene folder (or file) of the uploaded archive of `scene_id`, extracted with the archive checks (room
        made first: deleted scenes and the least recently used ones dropped)."""
        folder = self.scenes_root / validate_key(scene_id)
        marker = folder / _SCENE_MARKER
        if not marker.is_file():
            if self.existing_scenes is not None:
                self.drop_deleted_scenes(self.existing_scenes)
            self._extract_scene(folder, archive_key)
            self.evict(keep=scene_id)
        try:
            os.utime(marker)  # its last use, for the LRU order
        except OSError:
            pass
        relative = json.loads(marker.read_text(encoding="utf-8"))["root"]
        return folder / _TREE / relative if relative else folder / _TREE

    def cached_scenes(self) -> list[CachedScene]:
        """The extracted scenes, least recently used first."""
        found = []
        if not self.scenes_root.is_dir():
            return found
        for folder in self.scenes_root.iterdir():
            marker = folder / _SCENE_MARKER
            try:
                used = marker.stat().st_mtime
                size = int(json.loads(marker.read_text(encoding="utf-8")).get("bytes", 0))
            except (OSError, ValueError):
                continue  # being published or dropped by another process
            found.append(CachedScene(folder.name, folder, size, used))
        return sorted(found, key=lambda scene: (scene.last_used, scene.scene_id))

    def drop_scene(self, scene_id: str) -> bool:
        """Remove a scene's extracted files (renamed away first, so a reader sees all of them or none)."""
        folder = self.scenes_root / validate_key(scene_id)
        if not folder.exists():
            return False
        self.temp_root.mkdir(parents=True, exist_ok=True)
        doomed = self.temp_root / f"drop-{uuid.uuid4().hex}"
        try:
            os.rename(folder, doomed)
        except OSError:
            return False  # another process dropped it first
        shutil.rmtree(doomed, ignore_errors=True)
        return True

    def drop_deleted_scenes(self, existing_scenes: ExistingScenes) -> list[str]:
        """Drop the cached scenes the job store no longer holds; their ids."""
        cached = [scene.scene_id for scene in self.cached_scenes()]
        if not cached:
            return []
        live = existing_scenes(cached)
        dropped = [scene_id for scene_id in cached if scene_id not in live and self.drop_scene(scene_id)]
        if dropped:
            log.info("scene cache: dropped %d deleted scene(s): %s", len(dropped), ", ".join(dropped))
        return dropped

    def evict(self, keep: str | None = None, now: float | None = None) -> list[str]:
        """Drop the least recently used scenes until the cache holds at most `max_scene_bytes`; never `keep` nor a
        scene used within `min_idle_s`. The ids dropped."""
        if self.max_scene_bytes is None:
            return []
        now = time.time() if now is None else now
        scenes = self.cached_scenes()
        total = sum(scene.size for scene in scenes)
        dropped = []
        for scene in scenes:
            if total <= self.max_scene_bytes:
                break
            if scene.scene_id == keep or now - scene.last_used < self.min_idle_s:
                continue
            if self.drop_scene(scene.scene_id):
                total -= scene.size
                dropped.append(scene.scene_id)
        if dropped:
            log.info("scene cache: dropped %d least recently used scene(s) (%s); %d bytes cached, cap %d",
                     len(dropped), ", ".join(dropped), total, self.max_scene_bytes)
        if total > self.max_scene_bytes:
            log.warning("scene cache: %d bytes cached, above the cap of %d: the rest is in use", total,
                        self.max_scene_bytes)
        return dropped

    def _extract_scene(self, folder: Path, archive_key: str) -> None:
        work = self._temp_dir()
        try:
            archive = work / "archive"
            with archive.open("wb") as out:
                for chunk in self.store.iter_chunks(archive_key):
                    out.write(chunk)
            staged = work / "scene"
            root = safe_extract(archive, staged / _TREE, self.limits)
            relative = root.relative_to((staged / _TREE).resolve()).as_posix()
            size = _tree_bytes(staged / _TREE)
            (staged / _SCENE_MARKER).write_text(json.dumps({"root": "" if relative == "." else relative,
                                                            "bytes": size}))
            folder.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.rename(staged, folder)
            except OSError:
                if not (folder / _SCENE_MARKER).is_file():  # another process published it first: keep theirs
                    raise
        finally:
            shutil.rmtree(work, ignore_errors=True)

    def workdir(self) -> tempfile.TemporaryDirectory:
        """A scratch folder inside the cache (removed when the context ends)."""
        self.temp_root.mkdir(parents=True, exist_ok=True)
        return tempfile.TemporaryDirectory(prefix="work-", dir=self.temp_root)


def upload_folder(store: ObjectStore, folder: Path, prefix: str, last: Sequence[str] = ()) -> list[ObjectInfo]:
    """Store every file directly in `folder` under `prefix` + its name; the names in `last` go last (a
    checkpoint's metadata, whose presence says the folder is complete)."""
    files = sorted((path for path in Path(folder).iterdir() if path.is_file()), key=lambda p: (p.name in last, p.name))
    stored = []
    for path in files:
        with path.open("rb") as data:
            stored.append(store.put_file(prefix + path.name, data))
    return stored


def download_prefix(store: ObjectStore, prefix: str, folder: Path) -> list[Path]:
    """Copy every object directly under `prefix` into `folder` (created), by name; the local files."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    copies = []
    for info in store.list(prefix):
        name = info.key[len(prefix):]
        if not name or "/" in name:
            continue
        target = folder / name
        with target.open("wb") as out:
            for chunk in store.iter_chunks(info.key):
                out.write(chunk)
        copies.append(target)
    return copies
