#!/usr/bin/env bash
# Install Debian's Prometheus server for the monitoring test (tests/monitoring), if it is missing. The test runs
# the binary itself (/usr/bin/prometheus) on a free loopback port with its own config and storage folder.
set -euo pipefail
exec bash "$(dirname "$0")/ensure_debian_package.sh" /usr/bin/prometheus "the monitoring test" prometheus
