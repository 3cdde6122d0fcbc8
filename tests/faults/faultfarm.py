"""The fault tests' farm: tests/farm_harness.py's `Farm` with every process breakable. Redis of its own (killed
and started again, empty), moto behind a TCP proxy (killed for an outage, moto keeps the objects), uvicorn (killed
and started again on the same port), gpu workers (SIGKILLed mid-chunk and started again) and one cpu worker
running the reconciler; PostgreSQL holds the job store; a tiny NeRF-W checkpoint is stored at start.

Short leases and reconcile intervals (`WORKER_ENV`) make a lost worker or message visible in about two seconds.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from farm_harness import CPU_WORKER, Chunk, Farm, FarmOptions, RedisProcess, gpu_workers  # noqa: E402
from farm_servers import AWS_TEST_ENV  # noqa: E402

__all__ = ["AWS_TEST_ENV", "BUCKET", "CHUNK_LEASE_S", "CHUNK_MAX_ATTEMPTS", "NERF_CHECKPOINT_EVERY", "STAGE_LEASE_S",
           "RedisProcess", "check_dataset", "fault_farm_options"]

BUCKET = "lens-faults"
CHUNK_LEASE_S = 3.0
RECONCILE_INTERVAL_S = 0.5
RECONCILE_GRACE_S = 1.5
CHUNK_MAX_ATTEMPTS = 3
STAGE_LEASE_S = 6.0
NERF_CHECKPOINT_EVERY = 8
WORKER_ENV = {
    "LENS_STAGE_LEASE_S": str(STAGE_LEASE_S),
    "LENS_NERF_CHECKPOINT_EVERY": str(NERF_CHECKPOINT_EVERY),
    "LENS_CHUNK_LEASE_S": str(CHUNK_LEASE_S),
    "LENS_RECONCILE_INTERVAL_S": str(RECONCILE_INTERVAL_S),
    "LENS_RECONCILE_GRACE_S": str(RECONCILE_GRACE_S),
    "LENS_CHUNK_MAX_ATTEMPTS": str(CHUNK_MAX_ATTEMPTS),
    "LENS_TORCH_THREADS": "1",
    "OMP_NUM_THREADS": "1",
}
"""Worker settings of the fault farm: a chunk whose worker is silent for 3 s (its lease, renewed every 0.75 s) is
handed on within 0.5 s more. A stage whose worker is silent for 6 s (its lease) is sent again, and NeRF-W training
stores a resume checkpoint every 8 steps (about 15 s of the fast preset on the toy world under load)."""


def fault_farm_options(gpu: int = 2) -> FarmOptions:
    """`gpu` gpu workers and the cpu worker, the fault-injection hook installed (faultinjection.py: it does nothing
    until a test arms LENS_FAULT_INJECTION), the broker's keys unprefixed and its calls timing out after 1 s."""
    return FarmOptions(workers=gpu_workers(gpu, CPU_WORKER), redis="private", database="postgres",
                       storage="s3-behind-proxy", bucket=BUCKET, fault_hook=True, checkpoint=True,
                       api_env={"LENS_BROKER_KEY_PREFIX": "", "LENS_BROKER_TIMEOUT_S": "1"}, worker_env=WORKER_ENV,
                       poll_s=0.1)


def check_dataset(farm: Farm, job: dict, views: int, chunk_size: int) -> list[Chunk]:
    """A succeeded render job has every view exactly once: in the store, in the dataset manifest, in the job
    manifest (with the stored sizes), in the ledger (chunks tiling the poses, all succeeded) and in the progress."""
    from services.storage.keys import view_key

    job_id = job["id"]
    assert job["state"] == "succeeded", f"{job}\n{farm.logs()}"
    expected = [view_key(job_id, i) for i in range(views)]
    assert farm.keys(f"jobs/{job_id}/views/") == expected  # sorted by key: nothing missing, nothing extra
    store = farm.store(direct=True)
    dataset = json.loads(store.get_bytes(f"jobs/{job_id}/dataset.json"))
    assert [frame["key"] for frame in dataset["metadata"]["synthetic"]["frames"]] == expected
    listed = [item["key"] for item in dataset["objects"]]
    assert len(listed) == len(set(listed)) and [key for key in listed if "/views/" in key] == expected
    manifest = json.loads(store.get_bytes(f"jobs/{job_id}/manifest.json"))
    sizes = {item["key"]: item["size"] for item in manifest["objects"]}
    assert len(sizes) == len(manifest["objects"])  # each object once
    assert set(expected) | {f"jobs/{job_id}/dataset.json"} <= set(sizes)
    stored = {info.key: info.size for info in store.list(f"jobs/{job_id}/")}
    assert all(stored[key] == size for key, size in sizes.items())  # the manifest matches the store
    chunks = farm.chunks(job_id)
    # ceil(views / chunk_size) chunks tile [0, views) in order, every one succeeded.
    assert [(c.first_pose, c.pose_count) for c in chunks] == [
        (first, min(chunk_size, views - first)) for first in range(0, views, chunk_size)]
    assert {c.state for c in chunks} == {"succeeded"}
    assert job["progress"]["done"] == job["progress"]["total"] == views
    return chunks
