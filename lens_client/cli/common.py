"""What every `lens farm` command shares: the API options, the client, errors as readable messages, output."""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from datetime import datetime
from typing import Any, TypeVar

import click
from pydantic import BaseModel

from lens_client import (
    DEFAULT_URL,
    KEY_ENV,
    URL_ENV,
    ApiError,
    LensClient,
    LensClientError,
    RetryPolicy,
    TransportError,
)
from lens_client.errors import Unauthorized

F = TypeVar("F", bound=Callable[..., Any])

EXIT_FAILED = 1
"""Exit status of a job that failed or was cancelled, and of any error."""
EXIT_TIMEOUT = 124
"""Exit status of a wait that ran out of time (as timeout(1))."""
CLI_RETRY = RetryPolicy(attempts=4, backoff_s=0.25, max_delay_s=5.0)
"""503s and broken connections are tried 4 times over about 2 s (a person is waiting at the terminal)."""


def api_options(function: F) -> F:
    """--url, --api-key and --json on a command."""
    options = [
        click.option("--url", envvar=URL_ENV, default=DEFAULT_URL, show_default=True, show_envvar=True,
                     help="Base URL of the farm API."),
        click.option("--api-key", envvar=KEY_ENV, default=None, show_envvar=True,
                     help="API key (create one with `lens admin create-key`)."),
        click.option("--json", "as_json", is_flag=True, help="Print the API's JSON instead of text."),
    ]
    for option in reversed(options):
        function = option(function)
    return function


def progress_option(function: F) -> F:
    return click.option("--progress/--no-progress", default=None,
                        help="Progress bars on stderr [default: when stderr is a terminal].")(function)


def show_progress(flag: bool | None) -> bool:
    return sys.stderr.isatty() if flag is None else flag


@contextmanager
def farm_client(url: str, api_key: str | None) -> Iterator[LensClient]:
    """A client for the command; every client error becomes a one-paragraph message and exit status 1."""
    try:
        with LensClient(url, api_key, retry=CLI_RETRY) as client:
            yield client
    except LensClientError as exc:
        raise click.ClickException(describe_error(exc, url)) from None


def describe_error(exc: LensClientError, url: str) -> str:
    """What went wrong, for a person: the API's error code, message, field and validation issues."""
    if isinstance(exc, TransportError):
        return (f"cannot reach the farm API at {url} ({type(exc.cause).__name__}: {exc.cause}); is `lens serve` "
                f"running there? Set --url or ${URL_ENV}.")
    if not isinstance(exc, ApiError):
        return str(exc)
    lines = [f"{exc.status} {exc.code}: {exc.message}"]
    for issue in exc.detail[1:]:
        where = ".".join(str(part) for part in issue.loc[1:]) or str(issue.loc[0] if issue.loc else "")
        lines.append(f"  also {where}: {issue.msg}")
    if isinstance(exc, Unauthorized):
        lines.append(f"Pass a valid key with --api-key or ${KEY_ENV} (create one with `lens admin create-key`).")
    return "\n".join(lines)


def echo_json(value: BaseModel | Sequence[BaseModel] | dict | list) -> None:
    """Pretty JSON on stdout."""
    if isinstance(value, BaseModel):
        data: Any = value.model_dump(mode="json")
    elif isinstance(value, list | tuple) and value and isinstance(value[0], BaseModel):
        data = [item.model_dump(mode="json") for item in value]
    else:
        data = value
    click.echo(json.dumps(data, indent=2))


def table(rows: Sequence[Sequence[object]], header: Sequence[str]) -> str:
    """Rows as left-aligned columns under `header`."""
    cells = [[str(cell) for cell in header], *[["-" if cell is None else str(cell) for cell in row] for row in rows]]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    return "\n".join("  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip()
                     for row in cells)


def human_bytes(size: int) -> str:
    value = float(size)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if value < 1024 or unit == "GiB":
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    raise AssertionError("unreachable")


def human_seconds(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    if seconds < 60:
        return f"{seconds:.1f} s"
    minutes, secs = divmod(int(round(seconds)), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m{secs:02d}s" if hours else f"{minutes}m{secs:02d}s"


def human_time(moment: datetime | None) -> str:
    return "-" if moment is None else moment.strftime("%Y-%m-%d %H:%M:%S")
