"""A worker machine's local copy of what it reads from object storage: scene archives (extracted), checkpoints,
rendered datasets.

Objects are mirrored under `<cache>/objects/<key>`; scenes are extracted under `<cache>/scenes/<scene id>/`.
Every entry is written beside its final place and renamed into it, so worker processes on one machine share the
cache without locks: a reader sees a complete entry or none, and two processes fetching the same entry at once
both succeed with the same content.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import uuid
from collections.abc import Iterable, Sequence
from pathlib import Path

from services.archives import ArchiveLimits, safe_extract
from services.storage import ObjectInfo, ObjectStore, validate_key

_SCENE_MARKER = "scene.json"
"""Inside a cached scene folder: where the scene root lies in the extracted tree."""
_TREE = "tree"


class LocalFiles:
    """Fetches objects and scenes into `root`, once per machine."""

    def __init__(self, store: ObjectStore, root: Path, limits: ArchiveLimits) -> None:
        self.store = store
        self.root = Path(root)
        self.limits = limits
        self.temp_root = self.root / "tmp"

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

    def scene_root(self, scene_id: str, archive_key: str) -> Path:
        """The scene folder (or file) of the uploaded archive of `scene_id`, extracted with the archive checks."""
        folder = self.root / "scenes" / validate_key(scene_id)
        marker = folder / _SCENE_MARKER
        if not marker.is_file():
            self._extract_scene(folder, archive_key)
        relative = json.loads(marker.read_text(encoding="utf-8"))["root"]
        return folder / _TREE / relative if relative else folder / _TREE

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
            (staged / _SCENE_MARKER).write_text(json.dumps({"root": "" if relative == "." else relative}))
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
