#!/usr/bin/env bash
# Start the Redis and PostgreSQL that the tests talk to, if they are down (DESIGN.md).
set -euo pipefail

if ! (exec 3<>/dev/tcp/127.0.0.1/6379) 2>/dev/null; then
  command -v redis-server >/dev/null || {
    echo "error: Redis is not running and redis-server is missing: apt-get install redis-server" >&2; exit 1; }
  redis-server --daemonize yes --bind 127.0.0.1 --port 6379 --save "" --appendonly no
fi

if ! (exec 3<>/dev/tcp/127.0.0.1/5432) 2>/dev/null; then
  command -v pg_ctlcluster >/dev/null || {
    echo "error: PostgreSQL is not running and is not installed: apt-get install postgresql" >&2; exit 1; }
  pg_ctlcluster --skip-systemctl-redirect "$(ls /etc/postgresql)" main start
fi

for _ in $(seq 1 50); do
  if (exec 3<>/dev/tcp/127.0.0.1/6379) 2>/dev/null && (exec 3<>/dev/tcp/127.0.0.1/5432) 2>/dev/null; then
    exit 0
  fi
  sleep 0.2
done
echo "error: Redis (127.0.0.1:6379) or PostgreSQL (127.0.0.1:5432) did not come up" >&2
exit 1
