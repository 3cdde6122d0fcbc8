#!/usr/bin/env bash
# Install Debian packages for a test that runs one of their binaries, if that binary is missing:
#
#   bash scripts/ensure_debian_package.sh BINARY "WHAT FOR" PACKAGE [PACKAGE...]
#
# (scripts/ensure_browser.sh and scripts/ensure_prometheus.sh). Tests run the binary themselves, so no package's
# system service is started during the install: a policy-rc.d that refuses is in place until the script ends.
set -euo pipefail

if [ "$#" -lt 3 ]; then
  echo "usage: $0 BINARY \"WHAT FOR\" PACKAGE [PACKAGE...]" >&2; exit 2
fi
BINARY=$1 PURPOSE=$2
shift 2
if [ -x "$BINARY" ]; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || {
    echo "error: $BINARY is missing; as root run: apt-get install $1" >&2; exit 1; }
  SUDO="sudo"
fi
command -v apt-get >/dev/null || {
  echo "error: $BINARY is missing and apt-get is not available; install $1 by hand" >&2; exit 1; }
echo "installing $1 (Debian package) for $PURPOSE" >&2
POLICY=/usr/sbin/policy-rc.d
if [ ! -e "$POLICY" ]; then
  # invoke-rc.d asks this script before starting a service; 101 = "action forbidden": the package installs, the
  # service does not start.
  printf '#!/bin/sh\nexit 101\n' | $SUDO tee "$POLICY" >/dev/null
  $SUDO chmod 755 "$POLICY"
  trap '$SUDO rm -f "$POLICY"' EXIT
fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "$@" >/dev/null
test -x "$BINARY" || { echo "error: apt-get did not install $BINARY" >&2; exit 1; }
