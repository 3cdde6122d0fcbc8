#!/usr/bin/env bash
# Install Debian's Prometheus server for the monitoring test (tests/monitoring), if it is missing. The test runs
# the binary itself (/usr/bin/prometheus) on a free loopback port with its own config and storage folder; the
# package's system service is kept from starting during the install (a policy-rc.d that refuses, removed after).
set -euo pipefail

if [ -x /usr/bin/prometheus ]; then
  exit 0
fi
SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  command -v sudo >/dev/null || {
    echo "error: /usr/bin/prometheus is missing; as root run: apt-get install prometheus" >&2; exit 1; }
  SUDO="sudo"
fi
command -v apt-get >/dev/null || {
  echo "error: /usr/bin/prometheus is missing and apt-get is not available; install Prometheus by hand" >&2; exit 1; }
echo "installing prometheus (Debian package) for the monitoring test" >&2
POLICY=/usr/sbin/policy-rc.d
if [ ! -e "$POLICY" ]; then
  # invoke-rc.d asks this script before starting a service; 101 = "action forbidden": the package installs, the
  # service does not start.
  printf '#!/bin/sh\nexit 101\n' | $SUDO tee "$POLICY" >/dev/null
  $SUDO chmod 755 "$POLICY"
  trap '$SUDO rm -f "$POLICY"' EXIT
fi
$SUDO apt-get update -qq
DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends prometheus >/dev/null
test -x /usr/bin/prometheus || { echo "error: apt-get did not install /usr/bin/prometheus" >&2; exit 1; }
