"""Server-sent events of a job (`GET /v1/jobs/{id}/events`): the text/event-stream parser and the job they update.

Each event is a JSON object with `id`, `type` (state, stage, progress or artifacts), `job_id`, `time` and its
type's fields (the server's `lens_core.events` documents them). `apply_event` folds one into a `Job`, so code
written against polled jobs (progress bars) works on the stream unchanged.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from lens_client.models import Job, JobState, Progress

EVENT_STREAM = "text/event-stream"
NO_STREAM_STATUSES = frozenset({404, 405, 406, 501})
"""Answers that mean "this server (or a proxy before it) has no event stream": fall back to polling."""


class EventsUnavailable(Exception):
    """The event stream cannot be used here (an older server, a proxy that strips it); poll instead."""


@dataclass(frozen=True)
class Message:
    """One text/event-stream message: an event (`data` set) or a comment / retry line (`data` None)."""

    id: str | None
    event: str | None
    data: str | None


def parse_stream(lines: Iterable[str]) -> Iterator[Message]:
    """Messages of a text/event-stream, per the WHATWG rules: `field: value` lines, a blank line ends a message,
    `:` lines are comments (yielded as data-less messages, so a waiting caller sees heartbeats)."""
    event_id, event, data = None, None, []
    for line in lines:
        if line == "":
            if data:
                yield Message(event_id, event, "\n".join(data))
            event, data = None, []
            continue
        if line.startswith(":"):
            yield Message(None, None, None)
            continue
        name, _, value = line.partition(":")
        value = value[1:] if value.startswith(" ") else value
        if name == "data":
            data.append(value)
        elif name == "event":
            event = value
        elif name == "id" and "\0" not in value:
            event_id = value
        elif name == "retry":
            yield Message(None, None, None)


def decode(message: Message) -> dict[str, Any]:
    """The event object of a message; the SSE id and type win over the JSON's."""
    event = json.loads(message.data or "{}")
    if message.id is not None:
        event["id"] = message.id
    if message.event is not None:
        event["type"] = message.event
    return event


def is_terminal(event: dict[str, Any]) -> bool:
    return event.get("type") == "state" and event.get("state") in {s.value for s in
                                                                   (JobState.succeeded, JobState.failed,
                                                                    JobState.cancelled)}


def apply_event(job: Job, event: dict[str, Any]) -> Job:
    """`job` as the event leaves it (state, current stage, progress)."""
    kind = event.get("type")
    update: dict[str, Any] = {}
    stages = list(job.stages)
    position = event.get("position")
    if position is None and "stage" in event:
        position = next((i for i, s in enumerate(stages) if s.name == event["stage"]), None)
    if kind == "state":
        update["state"] = JobState(event["state"])
    elif kind == "stage":
        update["stage"] = event["stage"]
        if position is not None and position < len(stages):
            stages[position] = stages[position].model_copy(update={"state": JobState(event["state"])})
    elif kind == "progress":
        progress = Progress(done=event["done"], total=event["total"], fraction=event.get("fraction"))
        update |= {"stage": event["stage"], "progress": progress}
        if position is not None and position < len(stages):
            stages[position] = stages[position].model_copy(update={"progress": progress})
    if kind == "stage" and event.get("state") == JobState.running.value:
        update["progress"] = Progress(done=0, total=0, fraction=None)
    update["stages"] = stages
    return job.model_copy(update=update)
