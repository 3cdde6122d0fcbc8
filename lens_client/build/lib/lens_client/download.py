"""Resumable downloads: `<dest>.part` grows until it is complete, then is renamed to `<dest>`.

A resume asks for `Range: bytes=<size of the partial>-` with `If-Range: <validator>`, the ETag (or
Last-Modified) that the first response carried, kept beside the partial in `<dest>.part.json`. The server
answers 206 with the rest when the object is unchanged, or 200 with all of it when it changed (the partial is
then started again). This works against the API's streaming endpoint and against presigned S3 URLs alike.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx

from lens_client.errors import DownloadError

ProgressCallback = Callable[[int, int | None], None]
"""Called with (bytes on disk, total bytes when known) as a download advances."""

_CONTENT_RANGE = re.compile(r"bytes (\d+)-(\d+)/(\d+|\*)")
_UNSATISFIED_RANGE = re.compile(r"bytes \*/(\d+)")
CHUNK_BYTES = 1024 * 1024


@dataclass(frozen=True)
class PartialFile:
    """The partial download of `dest` and what the server said about the object when it started."""

    dest: Path

    @property
    def path(self) -> Path:
        return self.dest.with_name(self.dest.name + ".part")

    @property
    def state_path(self) -> Path:
        return self.dest.with_name(self.dest.name + ".part.json")

    def size(self) -> int:
        return self.path.stat().st_size if self.path.is_file() else 0

    def validator(self) -> str | None:
        """The ETag or Last-Modified recorded when the partial was started, if any."""
        try:
            return json.loads(self.state_path.read_text(encoding="utf-8")).get("validator")
        except (OSError, ValueError, AttributeError):
            return None

    def start(self, validator: str | None) -> None:
        """Begin (or begin again) from byte 0, remembering the object's validator."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.path.write_bytes(b"")
        self.state_path.write_text(json.dumps({"validator": validator}), encoding="utf-8")

    def finish(self) -> Path:
        os.replace(self.path, self.dest)
        self.state_path.unlink(missing_ok=True)
        return self.dest

    def discard(self) -> None:
        self.path.unlink(missing_ok=True)
        self.state_path.unlink(missing_ok=True)


def response_validator(response: httpx.Response) -> str | None:
    """The strong validator to send back in If-Range: the ETag unless it is weak, else Last-Modified."""
    etag = response.headers.get("etag")
    if etag and not etag.startswith("W/"):
        return etag
    return response.headers.get("last-modified")


def range_headers(partial: PartialFile) -> dict[str, str]:
    """Headers of the next request: a Range from the partial's end (with its If-Range), or none."""
    offset = partial.size()
    if offset == 0:
        return {}
    headers = {"Range": f"bytes={offset}-"}
    validator = partial.validator()
    if validator:
        headers["If-Range"] = validator
    return headers


def total_of(response: httpx.Response) -> int | None:
    """The object's full size from a 200's Content-Length or a 206's Content-Range."""
    if response.status_code == 206:
        match = _CONTENT_RANGE.fullmatch(response.headers.get("content-range", "").strip())
        return int(match.group(3)) if match and match.group(3) != "*" else None
    length = response.headers.get("content-length")
    return int(length) if length and length.isdigit() else None


def unsatisfied_total(response: httpx.Response) -> int | None:
    """The object's size from a 416's `Content-Range: bytes */size`."""
    match = _UNSATISFIED_RANGE.fullmatch(response.headers.get("content-range", "").strip())
    return int(match.group(1)) if match else None


def write_body(response: httpx.Response, partial: PartialFile, expected: int | None,
               on_progress: ProgressCallback | None) -> None:
    """Append the body of a 200 (after restarting the partial) or a 206 (after checking it starts where the
    partial ends) to the partial file."""
    if response.status_code == 200:
        partial.start(response_validator(response))
    else:
        match = _CONTENT_RANGE.fullmatch(response.headers.get("content-range", "").strip())
        if match is None or int(match.group(1)) != partial.size():
            raise DownloadError(f"{partial.dest.name}: the server resumed at the wrong place "
                                f"(Content-Range {response.headers.get('content-range')!r}, have {partial.size()})")
    total = expected if expected is not None else total_of(response)
    done = partial.size()
    with partial.path.open("ab") as out:
        for chunk in response.iter_bytes(CHUNK_BYTES):
            out.write(chunk)
            done += len(chunk)
            if on_progress is not None:
                on_progress(done, total)
