"""A gpu worker SIGKILLed in the middle of a chunk, five times on one job, and started again each time: the job
still succeeds with every view exactly once, and the ledger records each lost attempt. One gpu worker renders, so
the job cannot finish around the kills. Real processes: Redis, PostgreSQL, moto, uvicorn, workers."""

from __future__ import annotations

import json
import re
import time

import pytest
from farm_harness import Farm
from faultfarm import CHUNK_LEASE_S, CHUNK_MAX_ATTEMPTS, check_dataset

from services.storage.keys import chunk_report_key, view_key
from workers.tasks.render import chunk_task_id

pytestmark = pytest.mark.slow

# 6 chunks of 8 views: up to 2 kills each (cap 3), so 12 chances for the 5 kills that must land mid-chunk; a kill
# often finds the worker already done with its chunk, and a re-run skips the stored views. Views of 4x the farm's
# usual pixels (about 0.1 s each on a quiet machine, 0.4 s under load) keep a chunk running for longer than one poll
# of the ledger and the store even on a fast machine (at 96 x 72, CI once finished the job after 4 kills).
VIEWS, CHUNK = 48, 8
WIDTH, HEIGHT = 192, 144
KILLS = 5


def stored_in(farm: Farm, job_id: str, chunk) -> int:
    """Views of `chunk` in the store."""
    keys = set(farm.keys(f"jobs/{job_id}/views/"))
    return sum(view_key(job_id, i) in keys for i in range(chunk.first_pose, chunk.first_pose + chunk.pose_count))


def kill_mid_chunk(farm: Farm, job_id: str, seen: dict) -> tuple[int, int, str, bool] | None:
    """SIGKILL the worker of a running chunk that stored at least one view in its current attempt, then start the
    worker again; (chunk, attempt, killed worker, whether that attempt had stored views) of the chunk the worker
    held when it died (read from the ledger after the kill: the worker may have moved on to its next chunk in
    between), None when it held none. `seen` keeps the views stored when each attempt was first seen running."""
    for chunk in farm.chunks(job_id):
        # At the cap, one more kill fails the job: that is the poison-chunk test's business.
        if chunk.state != "running" or chunk.attempts >= CHUNK_MAX_ATTEMPTS:
            continue
        worker = next((w for w in farm.gpu if w.alive() and w.owns(chunk.worker)), None)
        # Views of this chunk in the store now, against when this attempt was first seen running.
        stored = stored_in(farm, job_id, chunk)
        if worker is None or stored <= seen.setdefault((chunk.index, chunk.attempts), stored):
            continue
        worker.kill()
        held = [c for c in farm.chunks(job_id) if c.state == "running" and c.worker == chunk.worker]
        worker.start()
        if not held:
            return None
        return held[0].index, held[0].attempts, chunk.worker, (held[0].index, held[0].attempts) == (
            chunk.index, chunk.attempts)
    return None


def test_five_sigkills_mid_chunk_lose_and_duplicate_nothing(farm):
    farm.gpu[1].stop()  # the farm's fixture starts it again afterwards
    job_id = farm.submit(farm.render_body(VIEWS, CHUNK, WIDTH, HEIGHT))
    kills: list[tuple[int, int, str, bool]] = []
    seen: dict[tuple[int, int], int] = {}
    started = time.monotonic()
    deadline = started + 120
    while sum(with_views for *_, with_views in kills) < KILLS:
        assert time.monotonic() < deadline, f"{len(kills)} kills so far: {kills}\n{farm.chunks(job_id)}"
        assert farm.job(job_id)["state"] in ("queued", "running"), f"{farm.job(job_id)}\n{farm.logs()}"
        if (kill := kill_mid_chunk(farm, job_id, seen)) is not None:
            kills.append(kill)
            print(f"kill {len(kills)} at {time.monotonic() - started:.1f} s: {kill}")
        time.sleep(0.02)
    job = farm.wait_job(job_id, 120)
    print(f"job finished at {time.monotonic() - started:.1f} s")
    chunks = check_dataset(farm, job, VIEWS, CHUNK)

    # Every attempt is recorded: a chunk was claimed once, plus once more after each kill in the middle of it.
    killed = {index: sum(1 for i, *_ in kills if i == index) for index in range(len(chunks))}
    assert [chunk.attempts for chunk in chunks] == [1 + killed[chunk.index] for chunk in chunks]
    assert sum(chunk.attempts for chunk in chunks) == len(chunks) + len(kills) >= len(chunks) + KILLS
    store = farm.store(direct=True)
    for chunk in chunks:
        report = json.loads(store.get_bytes(chunk_report_key(job_id, chunk.index)))
        assert report["attempt"] == chunk.attempts
        assert report["rendered"] + report["skipped"] == chunk.pose_count
        if any(index == chunk.index and with_views for index, _, _, with_views in kills):
            # A killed attempt had stored views: the last attempt kept them and rendered only the rest.
            assert report["skipped"] >= 1
    # The reconciler handed on each lost attempt, naming the killed worker process.
    reconciler_log = farm.cpu.log.read_text(errors="replace")
    for index, _, worker, _ in kills:
        assert re.search(rf"{chunk_task_id(job_id, index)}: worker {re.escape(worker)} lost: no heartbeat for "
                         rf"[0-9.]+ s \(lease {CHUNK_LEASE_S:g} s\); sent again", reconciler_log), (index, worker)
    print(f"kills (chunk, attempt, worker): {kills}")
