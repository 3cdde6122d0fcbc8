"""The issue's decompression bombs against the fault farm's real processes: each is refused by the API at upload,
and, put into the store behind the API's back (as if an older API had taken it), refused again by the real cpu
worker while it extracts the scene, with the worker's peak memory (VmHWM of its process, /proc/<pid>/status)
asserted to stay put. The scene ends `invalid` with a reason naming the member or the limit, and nothing of the
bomb stays in the worker's cache.

Bombs (the issue's two, scaled to the test API's 2 MiB upload limit):
- a zip storing an `.npz` whose inner `images.npy` is 1.5 GiB of deflated zeros (about 1.5 MB): the `.npz`'s
  members count towards the archive's total as their headers declare them, so 1.5 GiB is over
  LENS_MAX_ARCHIVE_UNCOMPRESSED_BYTES (8 MiB in the test settings) before any byte expands (and its header's
  1.5 GiB is over LENS_MAX_ARRAY_BYTES, 1 GiB, too);
- 300 members of 1 MiB of zeros (about 320 kB): the eighth (`0007.bin`, after `transforms.json`'s 14 bytes and
  seven MiB) takes the total over LENS_MAX_ARCHIVE_UNCOMPRESSED_BYTES (8 MiB): the API refuses it from the member
  sizes, the worker's extraction stops there with 7 MiB written to disk (and removed), so what a scene may expand
  to is bounded on every worker.
"""

from __future__ import annotations

import io
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest
from farm_harness import FARM_OWNER
from test_cancel_stages import wait_for

from services.contracts import JobKind, TaskName, ValidateScenePayload
from services.db import Job, JobStage, Scene
from services.dispatch import Dispatcher

pytestmark = pytest.mark.slow

MiB = 1024**2
PEAK_GROWTH_LIMIT = 64 * MiB
"""Most the cpu worker's peak resident memory may grow while it handles both bombs. Unbounded, the first alone
took a worker to 2.6 GB (the issue); refused from the header it costs a few MiB."""
PEAK_LIMIT = 1024 * MiB
"""The cpu worker's peak resident memory, all its life (torch imported, the bombs handled), stays under 1 GiB."""


def npz_bomb(array_bytes: int = 1536 * MiB) -> bytes:
    """A zip storing `lego.npz`, whose `images.npy` is a float32 array of `array_bytes` bytes of zeros, deflated
    (streamed, never held in memory), plus small `poses` and `focal`."""
    inner = io.BytesIO()
    with zipfile.ZipFile(inner, "w", zipfile.ZIP_DEFLATED) as npz:
        with npz.open("images.npy", "w", force_zip64=True) as member:
            np.lib.format.write_array_header_1_0(
                member, {"descr": "<f4", "fortran_order": False, "shape": (array_bytes // 4,)})
            zeros = bytes(16 * MiB)
            for _ in range(array_bytes // len(zeros)):
                member.write(zeros)
        for name, array in (("poses.npy", np.tile(np.eye(4, dtype=np.float32), (4, 1, 1))),
                            ("focal.npy", np.float32(10.0))):
            buffer = io.BytesIO()
            np.save(buffer, array)
            npz.writestr(name, buffer.getvalue())
    outer = io.BytesIO()
    with zipfile.ZipFile(outer, "w", zipfile.ZIP_STORED) as archive:
        archive.writestr("lego.npz", inner.getvalue())
    return outer.getvalue()


def members_bomb(count: int = 300) -> bytes:
    """A zip of a nerfstudio `transforms.json` and `count` members of 1 MiB of zeros each, deflated (about 1 kB
    each)."""
    buffer = io.BytesIO()
    zeros = bytes(MiB)
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        archive.writestr("scene/transforms.json", '{"frames": []}')
        for index in range(count):
            archive.writestr(f"scene/data/{index:04d}.bin", zeros)
    return buffer.getvalue()


def vm_hwm_bytes(pid: int) -> int:
    """The peak resident set size of process `pid` (VmHWM), bytes."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) * 1024
    raise AssertionError(f"no VmHWM for process {pid}")


def behind_the_api(farm, archive: bytes, scene_format: str, root: str) -> tuple[str, str]:
    """Store `archive` as a scene's upload, record the scene and its validation job, and send the job; (scene id,
    job id)."""
    database = farm.database()
    try:
        with database.session() as session:
            scene = Scene(name="bomb", format=scene_format, root=root, archive_key="", archive_kind="zip",
                          archive_bytes=len(archive), archive_members=0, owner=FARM_OWNER)
            session.add(scene)
            session.flush()
            scene.archive_key = f"scenes/{scene.id}/archive.zip"
            job = Job(kind=JobKind.validate_scene.value, scene_id=scene.id, request={"scene_id": scene.id},
                      request_hash="", owner=FARM_OWNER, stages=[JobStage(position=0, name="validate_scene")])
            session.add(job)
            session.flush()
            scene.validation_job_id = job.id
            scene_id, job_id = scene.id, job.id
    finally:
        database.dispose()
    farm.store().put_bytes(f"scenes/{scene_id}/archive.zip", archive)
    dispatcher = Dispatcher(farm.redis.url)
    try:
        dispatcher.send(TaskName.validate_scene, ValidateScenePayload(job_id=job_id, scene_id=scene_id), job_id)
    finally:
        dispatcher.close()
    return scene_id, job_id


@pytest.mark.parametrize("bomb, scene_format, root, api_answer, worker_reason", [
    (npz_bomb, "tiny_nerf", "lego.npz", (413, "archive_too_large"),
     "lego.npz/images.npy: uncompressed size exceeds 8388608 bytes (decompression bomb?)"),
    (members_bomb, "nerfstudio", "scene", (413, "archive_too_large"),
     "scene/data/0007.bin: uncompressed size exceeds 8388608 bytes (decompression bomb?)"),
], ids=["huge-inner-npz", "300-members-of-zeros"])
def test_a_bomb_is_refused_and_the_worker_memory_stays_flat(farm, bomb, scene_format, root, api_answer,
                                                            worker_reason):
    archive = bomb()
    assert len(archive) < 2 * MiB  # under the test API's LENS_MAX_UPLOAD_BYTES: the bomb itself is what is refused
    response = farm.http.post("/v1/scenes", files={"archive": ("bomb.zip", archive, "application/zip")})
    assert (response.status_code, response.json()["error"]["code"]) == api_answer, response.text

    farm.cpu.stop()  # a fresh cpu worker: its VmHWM is its start-up peak, then whatever the bomb adds
    farm.cpu.start()
    farm.cpu.wait_ready()
    time.sleep(1.0)  # past the start-up (the reconciler's first pass, imports) before the baseline is read
    baseline = vm_hwm_bytes(farm.cpu.pid)
    scene_id, job_id = behind_the_api(farm, archive, scene_format, root)
    job = farm.wait_job(job_id, 60)
    peak = vm_hwm_bytes(farm.cpu.pid)
    print(f"cpu worker VmHWM: {baseline / MiB:.0f} MiB before, {peak / MiB:.0f} MiB after the bomb")
    assert (job["state"], job["error"]["reason"]) == ("failed", "scene_invalid"), job
    scene = wait_for(lambda: farm.http.get(f"/v1/scenes/{scene_id}").json(), 5, "scene", farm)
    assert scene["validation"]["status"] == "invalid"
    assert worker_reason in scene["validation"]["error"], scene["validation"]["error"]
    assert "cpu1-cache" not in scene["validation"]["error"]
    assert peak - baseline < PEAK_GROWTH_LIMIT and peak < PEAK_LIMIT, (baseline, peak)
    cache = farm.workdir / "cpu1-cache"
    assert not (cache / "scenes" / scene_id).exists()
    assert not any((cache / "tmp").iterdir()) if (cache / "tmp").exists() else True
