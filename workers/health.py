"""`python -m workers.health HEARTBEAT_FILE [--max-age S]`: exit 0 while the worker's heartbeat is fresh, else 1.

For container health checks that should not load the farm's settings or Celery (see workers.heartbeat).
"""

from __future__ import annotations

import argparse
import sys

from workers.heartbeat import check_heartbeat

DEFAULT_MAX_AGE_S = 60.0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m workers.health", description=__doc__.splitlines()[0])
    parser.add_argument("heartbeat_file")
    parser.add_argument("--max-age", type=float, default=DEFAULT_MAX_AGE_S, help="seconds (default %(default)s)")
    args = parser.parse_args(argv)
    status = check_heartbeat(args.heartbeat_file, args.max_age)
    print(status.message, file=sys.stdout if status.healthy else sys.stderr)
    return 0 if status.healthy else 1


if __name__ == "__main__":
    sys.exit(main())
