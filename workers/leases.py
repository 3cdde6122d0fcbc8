"""The lease of a claimed render chunk, and of a running stage, renewed from a thread while the task runs.

A chunk's lease is its `heartbeat_at` in the render ledger. The worker renews it every `LENS_CHUNK_LEASE_S / 4`
seconds for as long as the process lives, whatever the task is doing (a slow view, an object store retrying
through an outage), so a lease expires only when the process is gone: killed, preempted, its machine lost. The
reconciler then hands the chunk to another worker (`workers.reconciler`). A renewal that finds the chunk no
longer its own stops renewing; the task itself sees that at its next view (`JobContext.advance_chunk`).

A stage's lease is `job_stages.heartbeat_at`, started by `services.domain.states.mark_running` and renewed the
same way (every `LENS_STAGE_LEASE_S / 4` seconds) by `StageLeaseKeeper` while the task that runs the stage lives;
the reconciler sends a stage whose lease lapsed again.
"""

from __future__ import annotations

import logging
import threading

from services.db import Database, utcnow
from workers import jobstate

log = logging.getLogger("lens.workers")

RENEWALS_PER_LEASE = 4
"""Renewals in one lease period: the lease survives three missed renewals (a busy database, a long pause)."""


class LeaseKeeper:
    """Renews the lease of `worker` on chunk `index` of `job_id` from a daemon thread between `start` and `stop`."""

    def __init__(self, db: Database, job_id: str, index: int, worker: str, lease_s: float) -> None:
        self.db = db
        self.job_id = job_id
        self.index = index
        self.worker = worker
        self.interval_s = lease_s / RENEWALS_PER_LEASE
        self.what = f"render chunk {index} of job {job_id}"
        """What the lease is on, for the log and the renewing thread's name."""
        self.lost = threading.Event()
        """Set when a renewal found the chunk handed to another worker."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def renew(self) -> bool:
        """Renew now; False when the chunk is no longer this worker's."""
        with self.db.session() as session:
            return jobstate.touch_chunk(session, self.job_id, self.index, self.worker, utcnow())

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                if not self.renew():
                    self.lost.set()
                    return
            except Exception as exc:  # the job store is unreachable: the next renewal tries again
                log.warning("lease of %s not renewed: %s", self.what, exc)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name=f"lens-lease {self.what}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=self.interval_s + 30)
            self._thread = None

    def __enter__(self) -> LeaseKeeper:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class StageLeaseKeeper(LeaseKeeper):
    """Renews the lease of `worker` on the running `stage` of `job_id` from a daemon thread between `start` and
    `stop`; `lost` is set when the stage ended or was handed to another worker."""

    def __init__(self, db: Database, job_id: str, stage: str, worker: str, lease_s: float) -> None:
        super().__init__(db, job_id, -1, worker, lease_s)
        self.stage = stage
        self.what = f"stage {stage} of job {job_id}"

    def renew(self) -> bool:
        with self.db.session() as session:
            return jobstate.touch_stage(session, self.job_id, self.stage, self.worker, utcnow())
