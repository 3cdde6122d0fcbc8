"""Resume checkpoints of the long training stages (NeRF-W, CoordiNet) in object storage.

While a stage trains, its worker copies every periodic checkpoint (safetensors weights and optimiser state, JSON
metadata with the step or epoch counter; never a pickle) to `jobs/{id}/resume/{stage}/`, its metadata file last
after the old one was removed, so a metadata file there always describes complete weights. When the stage is sent
again (its worker was lost: `workers.reconciler`), the next worker copies that folder into its working area and
the training continues from the stored step instead of step 0. The folder is removed once the stage ends (done,
cancelled or failed), before the job's manifest lists its artifacts.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

from services.storage import ObjectStore, StorageError
from services.storage.keys import resume_prefix
from workers.files import download_prefix, upload_folder

log = logging.getLogger("lens.workers")


@dataclass(frozen=True)
class ResumeCheckpoint:
    """The resume folder of one stage of one job."""

    store: ObjectStore
    job_id: str
    stage: str
    metadata_file: str
    """The checkpoint's metadata file name (written last: its presence says the folder is complete)."""

    @property
    def prefix(self) -> str:
        return resume_prefix(self.job_id, self.stage)

    def fetch(self, folder: Path) -> bool:
        """Copy the stored checkpoint into `folder`; False (nothing copied) when there is none."""
        if not self.store.exists(self.prefix + self.metadata_file):
            return False
        download_prefix(self.store, self.prefix, folder)
        return (Path(folder) / self.metadata_file).is_file()

    def save(self, folder: Path) -> None:
        """Store the checkpoint in `folder` in place of the previous one (metadata removed first, written last)."""
        self.store.delete(self.prefix + self.metadata_file)
        upload_folder(self.store, Path(folder), self.prefix, last=(self.metadata_file,))

    def drop(self) -> None:
        """Remove the stored checkpoint (the stage ended); a storage error is logged, not raised."""
        try:
            self.store.delete_prefix(self.prefix)
        except StorageError as exc:
            log.warning("job %s: resume checkpoint of %s not removed: %s", self.job_id, self.stage, exc)
