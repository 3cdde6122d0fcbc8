"""The layers of docs/architecture.md, enforced: import-linter checks pyproject.toml's contracts on the tree, and
a scratch copy of the tree with one forbidden import per contract makes every contract fail (so the check is wired
to these packages and would see a break, rather than passing over an empty graph)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"
PACKAGES = ("lens_core", "lens_client", "lens_pictures", "services", "workers")
"""The root packages of [tool.importlinter], copied whole into the scratch tree."""
BREAKS = {
    "lens_core/scratch_break.py": "import celery\n",
    "services/api/scratch_break.py": "def lazy():\n    import torch\n\n    return torch\n",
    "workers/scratch_break.py": "from services.api.main import create_app\n",
    "lens_client/cli/scratch_break.py": "from lens_core.metrics import PoseErrors\n",
    "lens_pictures/scratch_break.py": "import workers.settings\n",
    "services/domain/scratch_break.py": "import celery\n",
}
"""One forbidden import per contract; the API's is inside a function, which the contract counts too."""


def lint_imports(root: Path) -> subprocess.CompletedProcess:
    """import-linter over the packages under `root` with `root/pyproject.toml`; no cache (it would write one)."""
    env = {**os.environ, "PYTHONPATH": str(root)}
    return subprocess.run([str(LINT_IMPORTS), "--no-logo", "--no-cache", "--config", str(root / "pyproject.toml")],
                          cwd=root, env=env, capture_output=True, text=True, timeout=120)


def test_the_tree_keeps_every_layer_contract():
    result = lint_imports(REPO_ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Contracts: 6 kept, 0 broken." in result.stdout, result.stdout


def test_a_forbidden_import_in_each_layer_breaks_its_contract(tmp_path):
    for package in PACKAGES:
        shutil.copytree(REPO_ROOT / package, tmp_path / package,
                        ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", "static"))
    shutil.copy(REPO_ROOT / "pyproject.toml", tmp_path / "pyproject.toml")
    for path, source in BREAKS.items():
        (tmp_path / path).write_text(source, encoding="utf-8")

    result = lint_imports(tmp_path)

    assert result.returncode == 1, result.stdout + result.stderr
    assert "Contracts: 0 kept, 6 broken." in result.stdout, result.stdout
    for line in ("lens_core.scratch_break -> celery", "services.api.scratch_break -> torch",
                 "workers.scratch_break -> services.api.main", "lens_client.cli.scratch_break -> lens_core.metrics",
                 "lens_pictures.scratch_break -> workers.settings", "services.domain.scratch_break -> celery"):
        assert line in result.stdout, result.stdout
