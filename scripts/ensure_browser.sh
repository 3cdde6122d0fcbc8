#!/usr/bin/env bash
# Install Debian's Chromium for the dashboard's browser test (tests/dashboard), if it is missing. Playwright
# drives this binary (/usr/bin/chromium); it never downloads a browser of its own.
set -euo pipefail
exec bash "$(dirname "$0")/ensure_debian_package.sh" /usr/bin/chromium "the dashboard browser test" \
  chromium fonts-dejavu-core
