"""Resume checkpoints of the long training stages (NeRF-W, CoordiNet) in object storage.

While a stage trains, its worker copies every periodic checkpoint (safetensors weights and optimiser state, JSON
metadata with the step or epoch counter; never a pickle) to `jobs/{id}/resume/{stage}/`, in two slots used in
turn (`a/`, `b/`): the older slot is emptied and filled, then `latest.json` names it. A worker killed at any point
leaves `latest.json` naming a complete checkpoint (or none yet). When the stage is sent again (its worker was lost:
`workers.reconciler`), the next worker copies the slot `latest.json` names into its working area and the training
continues from the stored step instead of step 0. Everything under the folder is removed once the stage ends (done,
cancelled or failed), before the job's manifest lists its artifacts.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

from services.storage import ObjectNotFound, ObjectStore, StorageError
from services.storage.keys import resume_prefix
from workers.files import download_prefix, upload_folder

log = logging.getLogger("lens.workers")

SLOTS = ("a", "b")
LATEST = "latest.json"


class ResumeCheckpoint:
    """The resume folder of one stage of one job."""

    def __init__(self, store: ObjectStore, job_id: str, stage: str, metadata_file: str) -> None:
        self.store = store
        self.job_id = job_id
        self.stage = stage
        self.metadata_file = metadata_file
        """The checkpoint's metadata file name (written last in its slot)."""
        self.slot: str | None = None
        """The slot `latest.json` names, once read or written."""

    @property
    def prefix(self) -> str:
        return resume_prefix(self.job_id, self.stage)

    def _latest(self) -> str | None:
        try:
            slot = json.loads(self.store.get_bytes(self.prefix + LATEST)).get("slot")
        except (ObjectNotFound, ValueError):  # none stored yet, or not JSON: no checkpoint to resume from
            return None
        return slot if slot in SLOTS else None

    def fetch(self, folder: Path) -> bool:
        """Copy the latest stored checkpoint into `folder`; False (nothing copied) when there is none."""
        self.slot = self._latest()
        if self.slot is None:
            return False
        download_prefix(self.store, f"{self.prefix}{self.slot}/", folder)
        return (Path(folder) / self.metadata_file).is_file()

    def save(self, folder: Path) -> None:
        """Store the checkpoint in `folder` in the slot `latest.json` does not name, then name that slot."""
        current = self.slot if self.slot is not None else self._latest()
        slot = SLOTS[1] if current == SLOTS[0] else SLOTS[0]
        self.store.delete_prefix(f"{self.prefix}{slot}/")
        upload_folder(self.store, Path(folder), f"{self.prefix}{slot}/", last=(self.metadata_file,))
        self.store.put_bytes(self.prefix + LATEST, json.dumps({"slot": slot}).encode(), "application/json")
        self.slot = slot

    def drop(self) -> None:
        """Remove every stored checkpoint of the stage (it ended); a storage error is logged, not raised."""
        try:
            self.store.delete_prefix(self.prefix)
        except StorageError as exc:
            log.warning("job %s: resume checkpoint of %s not removed: %s", self.job_id, self.stage, exc)
