"""Job events: one JSON shape for the farm's stream (`GET /v1/jobs/{id}/events`) and embedded runs' `events.jsonl`.

Every event is a flat JSON object with `id` (a string: the SSE id on the farm, a counter in a file), `type`,
`job_id` and `time` (ISO 8601, UTC), and the fields of its type:

    state      state, error ({reason, message} or null)      the job queued, running, succeeded, failed, cancelled
    stage      stage, position, state, error (str or null)   a stage started or ended
    progress   stage, done, total, fraction (null: total 0)  items of the running stage done
    artifacts  stage, count, bytes, views, items, error      the outputs once a stage succeeded: `items` are
                                                             {key, name, kind, size}, views only counted

`EventLog` writes them to a JSONL file (one object a line, flushed per line, so `tail -f` and `docker logs` see
each as it happens) and drives one progress bar per stage with an ETA on stderr.
"""

from __future__ import annotations

import json
import signal
import sys
import time
import uuid
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, Any

from tqdm import tqdm

EVENT_TYPES = ("state", "stage", "progress", "artifacts")
TERMINAL_STATES = ("succeeded", "failed", "cancelled")
EVENTS_FILE = "events.jsonl"
ProgressFn = Callable[[int, int], None]
"""on_progress(done, total) of a stage's items."""
PROGRESS_EVERY_S = 1.0
"""Longest gap between progress events of a stage whose total is unknown, seconds."""


EVENT_FIELDS = {
    "state": ("state", "error"),
    "stage": ("stage", "position", "state", "error"),
    "progress": ("stage", "done", "total", "fraction"),
    "artifacts": ("stage", "count", "bytes", "views", "items", "error"),
}
"""The fields of each event type, besides `COMMON_FIELDS`."""
COMMON_FIELDS = ("id", "type", "job_id", "time")


def iso_time(at: datetime) -> str:
    """`at` (naive means UTC) as ISO 8601 with a `Z`, millisecond precision."""
    aware = at.replace(tzinfo=timezone.utc) if at.tzinfo is None else at.astimezone(timezone.utc)
    return aware.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def fraction(done: int, total: int) -> float | None:
    return round(done / total, 6) if total else None


def job_event(event_id: str, kind: str, job_id: str, at: datetime, **fields: Any) -> dict[str, Any]:
    """One event of type `kind` (one of EVENT_TYPES) with its type's fields."""
    if kind not in EVENT_TYPES:
        raise ValueError(f"event type {kind!r} is not one of {EVENT_TYPES}")
    return {"id": event_id, "type": kind, "job_id": job_id, "time": iso_time(at), **fields}


def state_fields(state: str, error: Mapping[str, str] | None = None) -> dict[str, Any]:
    return {"state": state, "error": None if error is None else dict(error)}


def stage_fields(stage: str, position: int, state: str, error: str | None = None) -> dict[str, Any]:
    return {"stage": stage, "position": position, "state": state, "error": error}


def progress_fields(stage: str, done: int, total: int) -> dict[str, Any]:
    return {"stage": stage, "done": done, "total": total, "fraction": fraction(done, total)}


def artifacts_fields(stage: str, items: list[dict[str, Any]], views: int, size: int,
                     error: str | None = None) -> dict[str, Any]:
    """`items`: {key, name, kind, size} of every output but rendered views, which `views` counts; `size`: bytes of
    all of them, views included; `error`: why the outputs could not be listed."""
    return {"stage": stage, "count": len(items) + views, "bytes": size, "views": views, "items": items,
            "error": error}


class Terminated(Exception):
    """The process was asked to stop (SIGTERM: `docker stop`, `kill`)."""


def stop_on_sigterm() -> None:
    """Make SIGTERM raise `Terminated` in the main thread, so a run ends its events with `state cancelled` (and
    its files closed) instead of vanishing mid-line. For command-line entry points."""

    def terminate(signum: int, frame: object) -> None:
        raise Terminated("stopped by SIGTERM")

    signal.signal(signal.SIGTERM, terminate)


def show_bars(progress: bool | None, stream: IO[str] | None = None) -> bool:
    """Whether progress bars show: `progress`, or (None) whether stderr is a terminal."""
    stream = stream or sys.stderr
    return stream.isatty() if progress is None else progress


@dataclass(frozen=True)
class _Told:
    """The last progress event of a stage."""

    done: int
    total: int
    percent: int | None
    at: float


@dataclass
class EventLog:
    """The events of one embedded run: appended to `path` as JSONL and shown as progress bars.

    Stage names are the farm's (`nerf_train`, `poses`, `render`, `train_regressor`, and `scene` for the demo's
    toy world), so one reader follows both. Not thread-safe: one run, one thread.
    """

    path: Path | None
    """The JSONL file (truncated at start); None writes no file."""
    stages: tuple[str, ...]
    """Every stage of the run, in order (for "[2/4]" in the bar titles and `position`)."""
    progress: bool | None = None
    """Progress bars on stderr: None shows them on a terminal only."""
    job_id: str = field(default_factory=lambda: f"local-{uuid.uuid4().hex[:12]}")
    """The run's id in every event (embedded runs have no farm job id)."""
    stream: IO[str] | None = None
    """Where the bars go (default: stderr)."""
    _count: int = 0
    _file: IO[str] | None = None
    _bar: tqdm | None = None
    _last: dict[str, _Told] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = self.path.open("w", encoding="utf-8")
        self._bars = show_bars(self.progress, self.stream)

    def close(self) -> None:
        self._close_bar()
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> EventLog:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    # ---- events ------------------------------------------------------------------------------------------------
    def emit(self, kind: str, **fields: Any) -> dict[str, Any]:
        """Write one event now (flushed) and return it."""
        self._count += 1
        event = job_event(str(self._count), kind, self.job_id, datetime.now(timezone.utc), **fields)
        if self._file is not None:
            self._file.write(json.dumps(event, separators=(",", ":")) + "\n")
            self._file.flush()
        return event

    def state(self, state: str, error: Mapping[str, str] | None = None) -> None:
        self.emit("state", **state_fields(state, error))

    def start_stage(self, stage: str, total: int = 0) -> None:
        """The stage runs; `total` items when known (0: counted as they come)."""
        self._close_bar()
        self._last.pop(stage, None)
        self.emit("stage", **stage_fields(stage, self._position(stage), "running"))
        if self._bars:
            number = f"[{self._position(stage) + 1}/{len(self.stages)}] " if len(self.stages) > 1 else ""
            self._bar = tqdm(total=total or None, desc=f"{number}{stage}", unit="step", file=self.stream or sys.stderr,
                             dynamic_ncols=True, leave=True)

    def step(self, stage: str, done: int, total: int) -> None:
        """`done` of `total` items of the running stage. The bar moves on every call; a progress event is written
        when the whole percentage changes, at the end, or `PROGRESS_EVERY_S` after the last (unknown totals)."""
        percent = int(100 * done / total) if total else None
        now = time.monotonic()
        last = self._last.get(stage)
        due = last is None or (done != last.done and (percent != last.percent or done == total or (
            percent is None and now - last.at >= PROGRESS_EVERY_S)))
        if due:
            self.emit("progress", **progress_fields(stage, done, total))
            self._last[stage] = _Told(done, total, percent, now)
        if self._bar is not None:
            if self._bar.total != (total or None):
                self._bar.total = total or None
                self._bar.refresh()
            self._bar.update(done - self._bar.n)

    def end_stage(self, stage: str, state: str = "succeeded", error: str | None = None) -> None:
        """The stage ended; a success first completes its progress, as the farm's does (done = total)."""
        last = self._last.get(stage)
        if state == "succeeded" and last is not None and last.done < last.total:
            self.step(stage, last.total, last.total)
        self._close_bar()
        self.emit("stage", **stage_fields(stage, self._position(stage), state, error))

    def artifacts(self, stage: str, items: list[dict[str, Any]], views: int = 0, size: int = 0) -> None:
        self.emit("artifacts", **artifacts_fields(stage, items, views, size))

    @contextmanager
    def running(self) -> Iterator[EventLog]:
        """`state running`, then `succeeded`, or `failed` / `cancelled` (Ctrl-C, SIGTERM) when the body raises."""
        self.state("running")
        try:
            yield self
        except BaseException as exc:
            self.failed(exc)
            raise
        self.state("succeeded")

    def failed(self, exc: BaseException) -> None:
        """The run ended with `exc`: `cancelled` for an interrupt, else `failed` with the error's type and text."""
        if isinstance(exc, KeyboardInterrupt | Terminated):
            self.state("cancelled", {"reason": "interrupted", "message": str(exc) or "interrupted (Ctrl-C)"})
        else:
            self.state("failed", {"reason": type(exc).__name__, "message": str(exc)})

    @contextmanager
    def stage(self, stage: str, total: int = 0) -> Iterator[EventLog]:
        """`start_stage`, then `end_stage` as succeeded, or failed (with the error) when the body raises."""
        self.start_stage(stage, total)
        try:
            yield self
        except BaseException as exc:
            self.end_stage(stage, "failed", f"{type(exc).__name__}: {exc}")
            raise
        self.end_stage(stage)

    def _position(self, stage: str) -> int:
        return self.stages.index(stage) if stage in self.stages else len(self.stages)

    def _close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def read_events(path: Path) -> list[dict[str, Any]]:
    """Every event of a JSONL events file."""
    return [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines() if line.strip()]


def nerf_budget_progress(train: Any, on_progress: ProgressFn) -> Callable[[int, float], None]:
    """An `on_step(step, elapsed_s)` for NeRF-W training that reports steps of a projected total: `iterations`,
    or fewer when the wall-time budget `max_seconds` ends the run first (step * max_seconds / elapsed)."""

    def on_step(step: int, elapsed: float) -> None:
        total = train.iterations
        if train.max_seconds is not None and elapsed > 0:
            total = min(total, max(step, round(step * train.max_seconds / elapsed)))
        on_progress(step, total)

    return on_step


def output_items(out: Path, outputs: Mapping[str, str]) -> tuple[list[dict[str, Any]], int]:
    """A stage's outputs (name -> path) as artifact items {key: path under `out`, name, kind, size}, and their
    bytes (a folder counts every file in it)."""
    items, total = [], 0
    for name, value in outputs.items():
        path = Path(value)
        size = sum(f.stat().st_size for f in path.rglob("*") if f.is_file()) if path.is_dir() else (
            path.stat().st_size if path.exists() else 0)
        key = path.relative_to(out).as_posix() if path.is_relative_to(out) else path.as_posix()
        items.append({"key": key, "name": name, "kind": "folder" if path.is_dir() else "file", "size": size})
        total += size
    return items, total
