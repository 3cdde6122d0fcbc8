"""Scene validation in-process: an uploaded archive is extracted with the archive checks and read by lens_core."""

from __future__ import annotations

import io
import json
import sys
import zipfile
from pathlib import Path

import pytest

from services.contracts import JobKind, TaskName
from services.db import Scene

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from farm_harness import scene_archive  # noqa: E402


def add_scene(workers, archive: bytes | None, scene_format: str = "nerfstudio") -> tuple[str, str]:
    """A pending scene and its validation job; `archive` None leaves the scene's archive out of the store."""
    with workers.db.session() as session:
        scene = Scene(name="s", format=scene_format, archive_key="", archive_kind="zip",
                      archive_bytes=len(archive or b""), archive_members=0)
        session.add(scene)
        session.flush()
        scene.archive_key = f"scenes/{scene.id}/archive.zip"
        scene_id = scene.id
    if archive is not None:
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
    assert_no_worker_path(workers, scene.validation_error)


def assert_no_worker_path(workers, message: str) -> None:
    """Neither the worker's cache nor any other folder of this test's machine is named in `message`."""
    assert str(workers.settings.resolved_cache_dir) not in message and str(workers.root) not in message, message
    assert "/tmp" not in message and "worker-cache" not in message, message


def tiny_npz(truncate: bool = False, nan_pose: bool = False) -> bytes:
    """A tiny-NeRF `.npz` of 4 frames of 16 x 12: with `truncate`, its `images.npy` holds half of the bytes its
    header promises (4 x 12 x 16 x 3 float32 = 9,216 bytes of data); with `nan_pose`, pose 0 has a NaN."""
    import numpy as np

    poses = np.tile(np.eye(4, dtype=np.float32), (4, 1, 1))
    if nan_pose:
        poses[0, 0, 3] = np.nan
    buffer = io.BytesIO()
    np.savez(buffer, images=np.zeros((4, 12, 16, 3), np.float32), poses=poses, focal=np.float32(10))
    source, out = zipfile.ZipFile(io.BytesIO(buffer.getvalue())), io.BytesIO()
    with zipfile.ZipFile(out, "w") as archive:
        for name in source.namelist():
            data = source.read(name)
            archive.writestr(name, data[: len(data) // 2] if truncate and name == "images.npy" else data)
    return out.getvalue()


@pytest.mark.parametrize("npz, reason", [
    # The extraction's header check names the member inside the member.
    (dict(truncate=True), "scene/lego.npz/images.npy: array header claims more data than the member holds"),
    # The reader names its file by its path in the worker's cache: cut down to the path inside the archive.
    (dict(nan_pose=True), "scene/lego.npz: poses[0]: NaN or infinite value in pose"),
], ids=["truncated-array", "nan-pose"])
def test_a_bad_array_is_invalid_naming_the_member_not_the_cache(workers, npz, reason):
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("scene/lego.npz", tiny_npz(**npz))
    scene_id, job_id = add_scene(workers, buffer.getvalue(), "tiny_nerf")
    workers.run(TaskName.validate_scene.value, job_id=job_id, scene_id=scene_id)
    scene = read_scene(workers, scene_id)
    assert (scene.validation_status, scene.validation_error) == ("invalid", reason)
    assert_no_worker_path(workers, scene.validation_error)
    assert workers.job(job_id).error_reason == "scene_invalid"


def test_a_scene_whose_archive_is_gone_ends_invalid_not_pending(workers):
    # Not a reader's error: the store has no archive (input_missing). The job fails, and the scene ends invalid
    # with that reason instead of staying pending for ever.
    scene_id, job_id = add_scene(workers, None)
    workers.run(TaskName.validate_scene.value, job_id=job_id, scene_id=scene_id)
    scene = read_scene(workers, scene_id)
    job = workers.job(job_id)
    assert (job.state, job.error_reason) == ("failed", "input_missing")
    assert scene.validation_status == "invalid" and "archive.zip" in scene.validation_error
    assert_no_worker_path(workers, scene.validation_error)


def test_no_stage_runs_on_an_invalid_scene(workers):
    scene_id, job_id = add_scene(workers, b"not a zip at all")
    workers.run(TaskName.validate_scene.value, job_id=job_id, scene_id=scene_id)
    nerf = workers.add_job(JobKind.nerf_train.value, {"kind": "nerf_train", "scene_id": scene_id, "preset": "fast",
                                                      "steps": 2}, ("nerf_train",), scene_id=scene_id)
    workers.run(TaskName.nerf_train.value, job_id=nerf)
    job = workers.job(nerf)
    assert (job.state, job.error_reason, job.started_at) == ("failed", "scene_invalid", None)
    assert job.error_message.startswith(f"scene {scene_id} failed validation: ")


@pytest.mark.parametrize("archive", [b"not a zip at all"])
def test_a_corrupt_archive_is_invalid(workers, archive):
    scene_id, job_id = add_scene(workers, archive)
    workers.run(TaskName.validate_scene.value, job_id=job_id, scene_id=scene_id)
    assert read_scene(workers, scene_id).validation_status == "invalid"
    assert workers.job(job_id).error_reason == "scene_invalid"
