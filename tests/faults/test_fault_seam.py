"""Fault injection is a test seam: the worker's settings and runtime never import it, a test harness installs it
by naming its factory (`LENS_CHUNK_HOOK`), it fires only on the chunks its rules name, and production refuses it."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import pytest
from faultinjection import InjectedFault
from pydantic import ValidationError

from workers.hooks import load_chunk_hook, no_chunk_hook
from workers.settings import WorkerSettings

SECRET = "s" * 48


def test_production_code_imports_no_fault_injection():
    script = ("import sys, workers.settings, workers.runtime, workers.tasks.render; "
              "print(sorted(m for m in sys.modules if m.rsplit('.', 1)[-1] in ('faults', 'faultinjection')))")
    run = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                         env={k: v for k, v in os.environ.items() if not k.startswith("LENS_")})
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == "[]"


def test_a_worker_without_a_hook_runs_the_empty_one():
    assert load_chunk_hook(WorkerSettings(env="development")) is no_chunk_hook


def test_the_installed_hook_fires_on_the_named_chunks_only():
    settings = WorkerSettings(env="development", chunk_hook="faultinjection:chunk_hook",
                              fault_injection="raise:job-a:2, raise:job-b:0")
    hook = load_chunk_hook(settings)
    hook("job-a", 1, "claimed")  # another chunk of the poisoned job: nothing
    hook("job-c", 2, "claimed")  # the same index of another job: nothing
    hook("job-a", 2, "rendered")  # the right chunk, after its views: raise and kill act when it is claimed
    with pytest.raises(InjectedFault, match="injected fault in render chunk 2 of job job-a"):
        hook("job-a", 2, "claimed")
    with pytest.raises(InjectedFault, match="render chunk 0 of job job-b"):
        hook("job-b", 0, "claimed")


def test_a_held_chunk_waits_for_its_release_file_after_its_views(tmp_path, monkeypatch):
    monkeypatch.setenv("LENS_FAULT_HOLD_DIR", str(tmp_path))
    hook = load_chunk_hook(WorkerSettings(env="development", chunk_hook="faultinjection:chunk_hook",
                                          fault_injection="hold:*:1"))
    hook("job-a", 1, "claimed")  # before its views: no hold
    (tmp_path / "release-1").touch()
    started = time.monotonic()
    hook("job-b", 1, "rendered")  # any job (`*`), released already: returns at once
    assert time.monotonic() - started < 1.0
    (tmp_path / "release-1").unlink()
    releaser = threading.Timer(0.5, (tmp_path / "release-1").touch)
    releaser.start()
    started = time.monotonic()
    hook("job-a", 1, "rendered")  # held until the file appears, 0.5 s later (polled every 0.1 s)
    assert 0.4 < time.monotonic() - started < 5.0


def test_a_bad_rule_fails_when_the_hook_is_installed():
    settings = WorkerSettings(env="development", chunk_hook="faultinjection:chunk_hook", fault_injection="explode:j:1")
    with pytest.raises(ValueError, match="LENS_FAULT_INJECTION: rule 'explode:j:1' is not ACTION:JOB_ID:CHUNK_INDEX"):
        load_chunk_hook(settings)


@pytest.mark.parametrize(("field", "value", "message"), [
    ("chunk_hook", "faultinjection:chunk_hook", "LENS_CHUNK_HOOK: test hooks are for tests"),
    ("fault_injection", "kill:job:0", "LENS_FAULT_INJECTION: fault injection is for tests"),
])
def test_production_refuses_the_seam(field, value, message):
    with pytest.raises(ValidationError, match=message):
        WorkerSettings(env="production", secret_key=SECRET, **{field: value})


def test_a_hook_that_is_not_module_colon_factory_is_refused():
    with pytest.raises(ValidationError, match="chunk_hook"):
        WorkerSettings(env="development", chunk_hook="faultinjection.chunk_hook")
