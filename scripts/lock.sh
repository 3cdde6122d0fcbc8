#!/usr/bin/env bash
# Rewrite the lock files in requirements/ from pyproject.toml's ranges with pip-compile (pip-tools), keeping every
# version already locked unless UPGRADE=1. One lock per image: api (the base install), worker (base + torch) and
# dev (everything, what make and CI install). The api and worker locks are constrained to dev's versions, so the
# three agree. The locks are for CPython 3.11 on Linux x86_64, the platform of CI, the images and the farm;
# other interpreters (3.10, 3.12) install from pyproject's ranges.
set -euo pipefail
cd "$(dirname "$0")/.."
PIP_COMPILE="${PIP_COMPILE:-.venv/bin/pip-compile}"
export CUSTOM_COMPILE_COMMAND="make lock"
common=(--quiet --strip-extras --no-emit-index-url --no-emit-find-links --annotation-style line)
if [ "${UPGRADE:-0}" = "1" ]; then common+=(--upgrade); fi
"$PIP_COMPILE" "${common[@]}" --extra dev --output-file requirements/dev.txt pyproject.toml
"$PIP_COMPILE" "${common[@]}" --extra worker -c requirements/dev.txt --output-file requirements/worker.txt pyproject.toml
"$PIP_COMPILE" "${common[@]}" -c requirements/dev.txt --output-file requirements/api.txt pyproject.toml
# The dev extra names the project itself (lens-farm[worker]); pip-compile writes that as `lens-farm @ file://<this
# folder>`, an absolute path that is wrong in any other clone. The project is installed by make (-e .), not the lock.
sed -i '/^lens-farm @ /d' requirements/dev.txt requirements/worker.txt requirements/api.txt
