"""The supported interpreters (`requires-python`, 3.10 to 3.12): every module of the project uses only what
Python 3.10 has, checked statically with vermin (only 3.11 runs the suite on these machines), and the client's
own distribution declares the same range."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

try:
    import tomllib  # novermin (the fallback below serves 3.10)
except ImportError:  # Python 3.10
    import tomli as tomllib

REPO_ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("lens_core", "lens_client", "lens_pictures", "services", "workers", "bench", "tests", "scripts", "deploy")


def test_every_module_runs_on_python_3_10():
    result = subprocess.run(
        [str(Path(sys.executable).with_name("vermin")), "--no-tips", "--violations", "--eval-annotations", "-t=3.10-",
         *(str(REPO_ROOT / name) for name in PACKAGES)],
        capture_output=True, text=True, timeout=300,
    )
    # vermin exits non-zero and lists each line that needs a newer Python (for example `enum.StrEnum`, 3.11).
    assert result.returncode == 0, result.stdout[-4000:]


def test_the_distributions_declare_3_10_to_3_12():
    farm = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    client = tomllib.loads((REPO_ROOT / "lens_client" / "pyproject.toml").read_text())["project"]
    assert farm["requires-python"] == client["requires-python"] == ">=3.10,<3.13"
    # Ranges in pyproject, exact versions in the locks: no `==` in the declared dependencies.
    declared = farm["dependencies"] + [d for extra in farm["optional-dependencies"].values() for d in extra]
    assert [d for d in declared if "==" in d] == []
    assert [d for d in client["dependencies"] if "==" in d] == []
