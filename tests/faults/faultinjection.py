"""Fault injection for the fault tests: make chosen render chunks kill their worker or raise, in real worker
processes. A test seam, not production code: the fault farm (faultfarm.py) installs it in its workers through
`LENS_CHUNK_HOOK=faultinjection:chunk_hook` (`workers.hooks`) with this folder on their PYTHONPATH.

`LENS_FAULT_INJECTION` holds comma-separated rules `ACTION:JOB_ID:CHUNK_INDEX` (JOB_ID `*`: any job):

- `kill`: the worker process sends itself SIGKILL once it has claimed that chunk (a chunk that always kills its
  worker: a driver crash, an out-of-memory kill);
- `raise`: the task raises `InjectedFault` there (a chunk that always fails with a bug);
- `hold`: once the chunk's views are stored, before it is finalised, the task waits (its lease renewed) until the
  file `release-{CHUNK_INDEX}` exists in the folder `LENS_FAULT_HOLD_DIR` names: a chunk held open, half done,
  for as long as the test wants (at most `HOLD_LIMIT_S`).

`WorkerSettings` refuses both variables unless `LENS_ENV=development`, so a deployed farm can never run it. The
fault tests start workers with it to check that poison chunks fail their job after the attempt cap without
stopping other jobs.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from workers.hooks import ChunkHook, ChunkPhase
from workers.settings import WorkerSettings

FaultAction = Literal["kill", "raise", "hold"]
ACTIONS: tuple[FaultAction, ...] = ("kill", "raise", "hold")
HOLD_DIR_ENV = "LENS_FAULT_HOLD_DIR"
HOLD_LIMIT_S = 300.0
"""A held chunk goes on after this long even if never released (a test that died does not hang the worker)."""


class InjectedFault(RuntimeError):
    """The failure a `raise` rule injects."""


@dataclass(frozen=True)
class FaultRule:
    """One rule of `LENS_FAULT_INJECTION`."""

    action: FaultAction
    """What happens: `kill` (SIGKILL the worker process) or `raise` (InjectedFault)."""
    job_id: str
    """The render job whose chunk is poisoned (`*`: every job)."""
    chunk_index: int
    """The chunk of that job (its index in the render ledger)."""


def parse_faults(text: str) -> tuple[FaultRule, ...]:
    """The rules of a `LENS_FAULT_INJECTION` value; ValueError naming the bad rule."""
    rules = []
    for part in (piece.strip() for piece in text.split(",")):
        if not part:
            continue
        fields = part.split(":")
        if len(fields) != 3 or fields[0] not in ACTIONS or not fields[1] or not fields[2].isdigit():
            raise ValueError(f"LENS_FAULT_INJECTION: rule {part!r} is not ACTION:JOB_ID:CHUNK_INDEX with ACTION one "
                             f"of {', '.join(ACTIONS)}")
        rules.append(FaultRule(fields[0], fields[1], int(fields[2])))
    return tuple(rules)


def chunk_hook(settings: WorkerSettings) -> ChunkHook:
    """The `workers.hooks` factory: a hook applying the first rule of `settings.fault_injection` that names the
    chunk, if any (the rules are parsed here, at worker start)."""
    rules: dict[tuple[str, int], FaultAction] = {}
    for rule in parse_faults(settings.fault_injection):
        rules.setdefault((rule.job_id, rule.chunk_index), rule.action)
    hold_dir = Path(os.environ.get(HOLD_DIR_ENV, "."))

    def on_chunk(job_id: str, chunk_index: int, phase: ChunkPhase) -> None:
        action = rules.get((job_id, chunk_index), rules.get(("*", chunk_index)))
        if action == "hold":
            if phase == "rendered":
                hold(hold_dir / f"release-{chunk_index}")
            return
        if phase != "claimed":
            return
        if action == "kill":
            os.kill(os.getpid(), signal.SIGKILL)
        if action is not None:
            raise InjectedFault(f"injected fault in render chunk {chunk_index} of job {job_id}")

    return on_chunk


def hold(release: Path) -> None:
    """Wait until `release` exists (or HOLD_LIMIT_S passed)."""
    deadline = time.monotonic() + HOLD_LIMIT_S
    while not release.exists() and time.monotonic() < deadline:
        time.sleep(0.1)
