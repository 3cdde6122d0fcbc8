"""Test-only fault injection: make chosen render chunks kill their worker or raise, in real worker processes.

`LENS_FAULT_INJECTION` holds comma-separated rules `ACTION:JOB_ID:CHUNK_INDEX`:

- `kill`: the worker process sends itself SIGKILL once it has claimed that chunk (a chunk that always kills its
  worker: a driver crash, an out-of-memory kill);
- `raise`: the task raises `InjectedFault` there (a chunk that always fails with a bug).

The setting is honoured only with `LENS_ENV=development` and refused at start in production
(`workers.settings.WorkerSettings`), so a deployed farm can never run it. The fault tests (tests/faults) start
workers with it to check that poison chunks fail their job after the attempt cap without stopping other jobs.
"""

from __future__ import annotations

import os
import signal
from dataclasses import dataclass
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:
    from workers.settings import WorkerSettings

FaultAction = Literal["kill", "raise"]
ACTIONS: tuple[FaultAction, ...] = ("kill", "raise")


class InjectedFault(RuntimeError):
    """The failure a `raise` rule injects."""


@dataclass(frozen=True)
class FaultRule:
    """One rule of `LENS_FAULT_INJECTION`."""

    action: FaultAction
    """What happens: `kill` (SIGKILL the worker process) or `raise` (InjectedFault)."""
    job_id: str
    """The render job whose chunk is poisoned."""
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


def before_chunk(settings: WorkerSettings, job_id: str, chunk_index: int) -> None:
    """Apply the first rule naming this chunk, if any (only in development; production refuses the setting)."""
    if not settings.fault_injection or settings.env != "development":
        return
    for rule in parse_faults(settings.fault_injection):
        if rule.job_id == job_id and rule.chunk_index == chunk_index:
            if rule.action == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            raise InjectedFault(f"injected fault in render chunk {chunk_index} of job {job_id}")
