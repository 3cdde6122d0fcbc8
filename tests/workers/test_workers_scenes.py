"""Scene validation in-process: an uploaded archive is extracted with the archive checks and read by lens_core."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from services.contracts import JobKind, TaskName
from services.db import Scene

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from farm_harness import scene_archive  # noqa: E402


def add_scene(workers, archive: bytes) -> tuple[str, str]:
    with workers.db.session() as session:
        scene = Scene(name="s", format="nerfstudio", archive_key="", archive_kind="zip", archive_bytes=len(archive),
                      archive_members=0)
        session.add(scene)
        session.flush()
        scene.archive_key = f"scenes/{scene.id}/archive.zip"
        scene_id = scene.id
    workers.store.put_bytes(f"scenes/{scene_id}/archive.zip", archive)
    job_id = workers.add_job(JobKind.validate_scene.value, {"scene_id": scene_id}, ("validate_scene",),
                             scene_id=scene_id)
    return scene_id, job_id


def read_scene(workers, scene_id: str) -> Scene:
    with workers.db.session() as session:
        scene = session.get(Scene, scene_id)
        session.expunge(scene)
        return scene


def test_a_toy_world_scene_is_valid(workers, tmp_path):
    from lens_core.datasets.toyworld import make_scene, write_scene

    write_scene(make_scene("indoor", n_train=3, n_test=2, width=16, height=12), tmp_path / "scene", progress=False)
    scene_id, job_id = add_scene(workers, scene_archive(tmp_path / "scene"))
    workers.run(TaskName.validate_scene.value, job_id=job_id, scene_id=scene_id)
    scene = read_scene(workers, scene_id)
    assert (scene.validation_status, scene.frames, scene.split_sizes) == ("valid", 5, {"train": 3, "test": 2})
    assert scene.metric_scale == 1.0 and len(scene.bounds["min"]) == 3
    assert workers.job(job_id).state == "succeeded"


def test_a_scene_with_a_missing_image_is_invalid_and_names_it(workers, tmp_path):
    from lens_core.datasets.toyworld import make_scene, write_scene

    folder = tmp_path / "scene"
    write_scene(make_scene("indoor", n_train=2, n_test=1, width=16, height=12), folder, progress=False)
    missing = json.loads((folder / "transforms.json").read_text())["frames"][1]["file_path"]
    (folder / missing).unlink()
    scene_id, job_id = add_scene(workers, scene_archive(folder))
    workers.run(TaskName.validate_scene.value, job_id=job_id, scene_id=scene_id)
    scene = read_scene(workers, scene_id)
    job = workers.job(job_id)
    assert scene.validation_status == "invalid" and Path(missing).stem in scene.validation_error
    assert (job.state, job.error_reason, job.error_message) == ("failed", "scene_invalid", scene.validation_error)


@pytest.mark.parametrize("archive", [b"not a zip at all"])
def test_a_corrupt_archive_is_invalid(workers, archive):
    scene_id, job_id = add_scene(workers, archive)
    workers.run(TaskName.validate_scene.value, job_id=job_id, scene_id=scene_id)
    assert read_scene(workers, scene_id).validation_status == "invalid"
    assert workers.job(job_id).error_reason == "scene_invalid"
