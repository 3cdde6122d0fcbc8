"""lens_core.events: the JSONL event log of embedded runs (one flushed line per event) and its progress bars
(on a terminal only, unless asked for)."""

from __future__ import annotations

import io
import json

import pytest

from lens_core.events import COMMON_FIELDS, EVENT_FIELDS, EventLog, read_events


class Terminal(io.StringIO):
    """A stream that says it is a terminal, as stderr does in an interactive shell."""

    def isatty(self) -> bool:
        return True


def test_each_event_is_on_disk_as_soon_as_it_is_emitted(tmp_path):
    path = tmp_path / "events.jsonl"
    with EventLog(path, ("scene", "nerf_train"), progress=False) as log:
        log.state("running")
        log.start_stage("scene", total=2)
        # Read by another file handle while the log is still open: flushed, one object a line.
        lines = path.read_text().splitlines()
        assert [json.loads(line)["type"] for line in lines] == ["state", "stage"]
        log.step("scene", 1, 2)
        log.end_stage("scene")
        log.artifacts("scene", [{"key": "scene/x.json", "name": "scene", "kind": "file", "size": 3}], size=3)
    events = read_events(path)
    for event in events:
        assert set(event) == set(COMMON_FIELDS) | set(EVENT_FIELDS[event["type"]])
    # end_stage completes the progress as the farm's finish_stage does: 1/2 told, then 2/2.
    assert [(e["done"], e["total"], e["fraction"]) for e in events if e["type"] == "progress"] == [
        (1, 2, 0.5), (2, 2, 1.0)]
    assert [e["position"] for e in events if e["type"] == "stage"] == [0, 0]
    assert events[-1]["count"] == 1 and events[-1]["bytes"] == 3


def test_progress_events_are_paced_by_whole_percent(tmp_path):
    with EventLog(tmp_path / "events.jsonl", ("render",), progress=False) as log:
        log.start_stage("render", total=1000)
        for done in range(1, 1001):
            log.step("render", done, 1000)
    progress = [e for e in read_events(tmp_path / "events.jsonl") if e["type"] == "progress"]
    # done = 1 (the first, 0%), then the first done of each whole percent 1..100 (10, 20, ..., 1000): 1 + 100.
    assert len(progress) == 101
    assert [e["done"] for e in progress[:3]] == [1, 10, 20] and progress[-1]["done"] == 1000


@pytest.mark.parametrize(("progress", "terminal", "shown"), [
    (None, False, False),  # piped (CI, nohup, docker logs): quiet
    (None, True, True),  # a terminal: bars
    (True, False, True),  # --progress: bars even when piped
    (False, True, False),  # --no-progress
])
def test_bars_show_on_a_terminal_or_when_asked(tmp_path, progress, terminal, shown):
    stream = Terminal() if terminal else io.StringIO()
    with EventLog(tmp_path / "events.jsonl", ("nerf_train", "render"), progress=progress, stream=stream) as log:
        log.start_stage("render", total=4)
        for done in range(1, 5):
            log.step("render", done, 4)
    text = stream.getvalue()
    if shown:
        # tqdm's bar: the stage title with its position, the count and [elapsed<remaining] (the ETA).
        assert "[2/2] render" in text and "4/4 [" in text and "<" in text
    else:
        assert text == ""
    assert len(read_events(tmp_path / "events.jsonl")) == 1 + 4  # stage running + 4 progress, either way


def test_sigterm_ends_the_log_with_cancelled(tmp_path):
    # A run as `lens demo` / `lens pipeline` make it (stop_on_sigterm, EventLog.running), stopped as `docker stop`
    # stops a container: SIGTERM while a stage runs.
    import signal
    import subprocess
    import sys
    import time

    path = tmp_path / "events.jsonl"
    script = (
        "import sys, time\n"
        "from pathlib import Path\n"
        "from lens_core.events import EventLog, stop_on_sigterm\n"
        "stop_on_sigterm()\n"
        "with EventLog(Path(sys.argv[1]), ('render',), progress=False) as log, log.running():\n"
        "    with log.stage('render', total=10):\n"
        "        time.sleep(60)\n"
    )
    process = subprocess.Popen([sys.executable, "-c", script, str(path)], stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    while not (path.exists() and len(path.read_text().splitlines()) == 2):  # state running, stage running
        assert time.monotonic() < deadline and process.poll() is None
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    process.wait(timeout=30)
    assert process.returncode != 0  # the exception still ends the process with an error status
    events = read_events(path)
    assert [(e["type"], e["state"]) for e in events] == [
        ("state", "running"), ("stage", "running"), ("stage", "failed"), ("state", "cancelled")]
    assert events[2]["error"] == "Terminated: stopped by SIGTERM"
    assert events[-1]["error"] == {"reason": "interrupted", "message": "stopped by SIGTERM"}
