#!/usr/bin/env bash
# Install Debian's Chromium for the dashboard's browser test (tests/dashboard), if it is missing. Playwright
# drives this binary (/usr/bin/chromium); it never downloads a browser of its own.
set -euo pipefail

if [ -x /usr/bin/chromium ]; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || {
    echo "error: /usr/bin/chromium is missing; as root run: apt-get install chromium" >&2; exit 1; }
  SUDO="sudo"
fi
command -v apt-get >/dev/null || {
  echo "error: /usr/bin/chromium is missing and apt-get is not available; install Chromium by hand" >&2; exit 1; }
echo "installing chromium (Debian package) for the dashboard browser test" >&2
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null
test -x /usr/bin/chromium || { echo "error: apt-get did not install /usr/bin/chromium" >&2; exit 1; }
