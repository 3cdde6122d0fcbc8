"""The domain package is torch-free and imports no web, queue or broker library, so the API (which must not
import torch) and every worker can share it."""

from __future__ import annotations

import subprocess
import sys

FORBIDDEN = ("torch", "fastapi", "starlette", "celery", "kombu", "redis", "workers", "services.api")
CORE_ALLOWED = {"lens_core", "lens_core.stage_graph"}
"""The one lens_core module the domain imports at load (torch-free); specs import the rest inside to_core()."""


def test_the_domain_imports_no_torch_web_queue_or_worker_code():
    modules = ["services.domain", "services.domain.vocabulary", "services.domain.stages", "services.domain.specs",
               "services.domain.documents", "services.domain.states"]
    script = (f"import sys, {', '.join(modules)}\n"
              f"print(','.join(m for m in sys.modules if m.split('.')[0] in {FORBIDDEN!r} or m in {FORBIDDEN!r}"
              f" or (m.startswith('lens_core') and m not in {CORE_ALLOWED!r})))")
    loaded = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True).stdout
    assert loaded.strip() == ""
