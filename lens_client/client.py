"""`LensClient`: every route of the LENS farm API over httpx, typed.

    from lens_client import LensClient

    with LensClient("http://farm:8000", api_key="lens_...") as farm:
        scene = farm.wait_for_scene(farm.upload_scene("scenes/kitchen.zip").id)
        job = farm.create_job({"kind": "nerf_train", "scene_id": scene.id, "preset": "fast"})
        job = farm.wait_for_job(job.id, timeout=3600, on_update=print)
        for artifact in farm.iter_artifacts(job.id):
            farm.download(artifact, f"out/{artifact.name}")

Requests that fail with 503 or a broken connection are tried again with exponential backoff (`RetryPolicy`).
A request that may have reached the server is repeated only when repeating it is safe: reads, deletes, and job
submissions, which carry an `Idempotency-Key` (one is made up when the caller gives none) so that a repeat
returns the same job. The API key is sent only to the API's own origin, never to a presigned storage URL.
"""

from __future__ import annotations

import os
import tempfile
import time
import uuid
import zipfile
from collections.abc import Callable, Generator, Iterator, Mapping
from pathlib import Path
from typing import Any, BinaryIO, TypeVar

import httpx
from pydantic import BaseModel

from lens_client.download import (
    PartialFile,
    ProgressCallback,
    range_headers,
    total_of,
    unsatisfied_total,
    write_body,
)
from lens_client.errors import (
    DownloadError,
    JobFailed,
    TransportError,
    WaitTimeout,
    error_for,
)
from lens_client.events import (
    EVENT_STREAM,
    NO_STREAM_STATUSES,
    EventsUnavailable,
    apply_event,
    decode,
    is_terminal,
    parse_stream,
)
from lens_client.models import (
    Artifact,
    ArtifactList,
    Job,
    JobKind,
    JobList,
    JobState,
    Liveness,
    Localization,
    Readiness,
    Scene,
    SceneList,
    ValidationStatus,
)
from lens_client.retry import RetryPolicy

DEFAULT_URL = "http://127.0.0.1:8000"
URL_ENV = "LENS_API_URL"
KEY_ENV = "LENS_API_KEY"
DEFAULT_TIMEOUT_S = 60.0
ARTIFACT_PAGE = 1000
SCENE_URI_SCHEMES = ("s3://", "file://")
LOCALIZE_BATCH = 64
"""Images per localize request (the server's default LENS_LOCALIZE_MAX_IMAGES)."""
IMAGE_MEDIA_TYPES = {".png": "image/png", ".jpg": "image/jpeg", ".jpeg": "image/jpeg", ".webp": "image/webp",
                     ".bmp": "image/bmp"}

Model = TypeVar("Model", bound=BaseModel)
RequestArgs = Callable[[], dict[str, Any]]
"""Makes the keyword arguments of one try (fresh, so a file body can be read again)."""


class _BearerAuth(httpx.Auth):
    """`Authorization: Bearer <key>` on requests to the API's own origin only."""

    def __init__(self, api_key: str | None, base_url: httpx.URL) -> None:
        self.api_key = api_key
        self.origin = _origin(base_url)

    def auth_flow(self, request: httpx.Request) -> Generator[httpx.Request, httpx.Response, None]:
        if self.api_key and _origin(request.url) == self.origin:
            request.headers["Authorization"] = f"Bearer {self.api_key}"
        yield request


def _origin(url: httpx.URL) -> tuple[str, str, int | None]:
    default_port = {"http": 80, "https": 443}.get(url.scheme)
    return url.scheme, url.host, url.port or default_port


class LensClient:
    """A client of one farm API. `base_url` and `api_key` default to $LENS_API_URL and $LENS_API_KEY."""

    def __init__(
        self,
        base_url: str | None = None,
        api_key: str | None = None,
        *,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        retry: RetryPolicy | None = None,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self.base_url = httpx.URL((base_url or os.environ.get(URL_ENV) or DEFAULT_URL).rstrip("/") + "/")
        self.api_key = api_key if api_key is not None else os.environ.get(KEY_ENV)
        self.retry = retry or RetryPolicy()
        self._http = httpx.Client(
            base_url=self.base_url,
            auth=_BearerAuth(self.api_key, self.base_url),
            timeout=timeout_s,
            transport=transport,
            headers={"User-Agent": "lens-client"},
        )

    def __enter__(self) -> LensClient:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    # ---- the request loop ------------------------------------------------------------------------------------

    def _url(self, path: str) -> httpx.URL:
        return self.base_url.join(path.lstrip("/"))

    def request(self, method: str, path: str, *, repeatable: bool, args: RequestArgs | None = None,
                retry_statuses: frozenset[int] | None = None) -> httpx.Response:
        """Send a request, trying again on the policy's statuses and on broken connections.

        `repeatable` says whether sending it twice is harmless; when it is not, only connections that failed
        before anything was sent (connect errors and timeouts) are tried again. Error answers raise `ApiError`.
        """
        statuses = self.retry.retry_statuses if retry_statuses is None else retry_statuses
        url = self._url(path)
        for attempt in range(1, self.retry.attempts + 1):
            last = attempt == self.retry.attempts
            try:
                response = self._http.request(method, url, **(args() if args else {}))
            except httpx.TransportError as exc:
                never_sent = isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout)
                if last or not (repeatable or never_sent):
                    raise TransportError(method, str(url), exc) from exc
                time.sleep(self.retry.delay(attempt))
                continue
            if response.status_code in statuses and not last:
                time.sleep(self.retry.delay(attempt, response.headers.get("retry-after")))
                continue
            if response.is_error:
                raise error_for(response)
            return response
        raise AssertionError("unreachable: the last attempt returns or raises")

    def _get(self, path: str, model: type[Model], params: Mapping[str, Any] | None = None) -> Model:
        query = {k: v for k, v in (params or {}).items() if v is not None}
        response = self.request("GET", path, repeatable=True, args=lambda: {"params": query})
        return model.model_validate_json(response.content)

    # ---- health ------------------------------------------------------------------------------------------------

    def health(self) -> Liveness:
        """GET /healthz: the API process answers (needs no key)."""
        return self._get("/healthz", Liveness)

    def ready(self) -> Readiness:
        """GET /readyz: database, broker and storage checks. An unready farm is an answer, not an error."""
        response = self._http.get(self._url("/readyz"))
        if response.status_code not in (200, 503):
            raise error_for(response)
        return Readiness.model_validate_json(response.content)

    # ---- scenes ------------------------------------------------------------------------------------------------

    def upload_scene(self, source: str | os.PathLike[str] | BinaryIO, name: str | None = None) -> Scene:
        """POST /v1/scenes with a scene archive (zip or tar), a scene folder (zipped on the fly) or an open file.

        The server checks the archive, stores it and queues its validation; see `wait_for_scene`.
        """
        if not isinstance(source, str | os.PathLike):
            return self._upload(source, name or "scene.zip", name)
        path = Path(source)
        if path.is_dir():
            with tempfile.TemporaryFile() as packed:
                zip_folder(path, packed)
                return self._upload(packed, f"{path.name}.zip", name or path.name)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such scene archive or folder")
        with path.open("rb") as archive:
            return self._upload(archive, path.name, name)

    def _upload(self, fileobj: BinaryIO, filename: str, name: str | None) -> Scene:
        start = fileobj.tell()

        def args() -> dict[str, Any]:
            fileobj.seek(start)
            return {"files": {"archive": (filename, fileobj, "application/octet-stream")},
                    "data": {"name": name} if name else {}}

        # A 503 comes before anything is stored; a broken connection may not, so only that is not repeated.
        response = self.request("POST", "/v1/scenes", repeatable=False, args=args)
        return Scene.model_validate_json(response.content)

    def register_scene(self, uri: str, name: str | None = None) -> Scene:
        """POST /v1/scenes with JSON: a scene archive already in the farm's object store (`s3://...`, `file://`)."""
        body = {"uri": uri, **({"name": name} if name else {})}
        response = self.request("POST", "/v1/scenes", repeatable=False, args=lambda: {"json": body})
        return Scene.model_validate_json(response.content)

    def create_scene(self, source: str | os.PathLike[str], name: str | None = None) -> Scene:
        """`register_scene` for an `s3://` or `file://` URI, `upload_scene` for a local archive or folder."""
        if isinstance(source, str) and source.startswith(SCENE_URI_SCHEMES):
            return self.register_scene(source, name)
        return self.upload_scene(source, name)

    def list_scenes(self, limit: int = 50, offset: int = 0,
                    validation: ValidationStatus | str | None = None) -> SceneList:
        """GET /v1/scenes: newest first."""
        return self._get("/v1/scenes", SceneList, {"limit": limit, "offset": offset, "validation": validation})

    def iter_scenes(self, validation: ValidationStatus | str | None = None, page: int = 200) -> Iterator[Scene]:
        """Every scene, page by page."""
        offset = 0
        while True:
            listing = self.list_scenes(page, offset, validation)
            yield from listing.items
            offset += len(listing.items)
            if not listing.items or offset >= listing.total:
                return

    def get_scene(self, scene_id: str) -> Scene:
        """GET /v1/scenes/{id}."""
        return self._get(f"/v1/scenes/{_segment(scene_id)}", Scene)

    def delete_scene(self, scene_id: str) -> None:
        """DELETE /v1/scenes/{id} (409 while an active job uses it)."""
        self.request("DELETE", f"/v1/scenes/{_segment(scene_id)}", repeatable=True)

    def wait_for_scene(self, scene_id: str, timeout: float | None = 300.0, poll: float = 0.5) -> Scene:
        """Poll until the scene's validation is no longer pending; `WaitTimeout` after `timeout` seconds."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            scene = self.get_scene(scene_id)
            if scene.validation.status != ValidationStatus.pending:
                return scene
            if deadline is not None and time.monotonic() + poll > deadline:
                raise WaitTimeout(f"validation of scene {scene_id}", timeout or 0.0, scene)
            time.sleep(poll)

    # ---- jobs --------------------------------------------------------------------------------------------------

    def create_job(self, body: Mapping[str, Any], idempotency_key: str | None = None) -> Job:
        """POST /v1/jobs: submit a job body (`kind` = nerf_train, poses, render, train_regressor or pipeline).

        The request carries `idempotency_key` (a fresh UUID when None), so the retries cannot submit twice.
        """
        key = idempotency_key or str(uuid.uuid4())
        payload = dict(body)
        response = self.request("POST", "/v1/jobs", repeatable=True,
                                args=lambda: {"json": payload, "headers": {"Idempotency-Key": key}})
        return Job.model_validate_json(response.content)

    def list_jobs(self, state: JobState | str | None = None, kind: JobKind | str | None = None,
                  scene_id: str | None = None, limit: int = 50, offset: int = 0) -> JobList:
        """GET /v1/jobs: newest first, filtered by state, kind and scene."""
        params = {"state": state, "kind": kind, "scene_id": scene_id, "limit": limit, "offset": offset}
        return self._get("/v1/jobs", JobList, params)

    def get_job(self, job_id: str) -> Job:
        """GET /v1/jobs/{id}: state, stage, progress, stages, timings, error."""
        return self._get(f"/v1/jobs/{_segment(job_id)}", Job)

    def cancel_job(self, job_id: str) -> Job:
        """POST /v1/jobs/{id}/cancel (409 `job_finished` once it has finished)."""
        response = self.request("POST", f"/v1/jobs/{_segment(job_id)}/cancel", repeatable=True)
        return Job.model_validate_json(response.content)

    def wait_for_job(self, job_id: str, timeout: float | None = None, poll: float = 1.0,
                     on_update: Callable[[Job], None] | None = None, raise_on_failure: bool = False,
                     on_event: Callable[[dict[str, Any]], None] | None = None, stream: bool = True) -> Job:
        """Follow the job until it succeeds, fails or is cancelled, and return it.

        It follows `GET /v1/jobs/{id}/events` (server-sent events; a dropped connection resumes with
        `Last-Event-ID`) and polls every `poll` seconds instead where the stream is unavailable (an older server,
        a proxy that strips it) or with `stream=False`. `on_update` sees the job after every event or poll (for
        progress bars), `on_event` every event. `WaitTimeout` after `timeout` seconds (None: no limit); with
        `raise_on_failure`, a failed or cancelled job raises `JobFailed`.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        job = self.get_job(job_id)
        if on_update is not None:
            on_update(job)
        if not job.finished and stream:
            try:
                job = self._follow_events(job, deadline, timeout, on_update, on_event)
            except EventsUnavailable:
                pass
        while not job.finished:
            if deadline is not None and time.monotonic() + poll > deadline:
                raise WaitTimeout(f"job {job_id}", timeout or 0.0, job)
            time.sleep(poll)
            job = self.get_job(job_id)
            if on_update is not None:
                on_update(job)
        if raise_on_failure and job.state != JobState.succeeded:
            raise JobFailed(job)
        return job

    def iter_events(self, job_id: str, last_event_id: str | None = None,
                    read_timeout_s: float | None = None) -> Iterator[dict[str, Any] | None]:
        """The job's events over one connection of `GET /v1/jobs/{id}/events`, after `last_event_id`; None for
        each heartbeat. Ends when the server closes the stream (after the terminal `state` event).

        `EventsUnavailable` when the server has no stream (404 from an older server or a proxy, 405, 406, 501, a
        5xx, an answer that is not text/event-stream); other errors raise as `ApiError`, the API's own 404 of an
        unknown job (told apart by its message) as `NotFound`."""
        headers = {"Accept": EVENT_STREAM, **({"Last-Event-ID": last_event_id} if last_event_id else {})}
        timeout = httpx.Timeout(self._http.timeout.connect, read=read_timeout_s or self._http.timeout.read)
        url = self._url(f"/v1/jobs/{_segment(job_id)}/events")
        with self._http.stream("GET", url, headers=headers, timeout=timeout) as response:
            content_type = response.headers.get("content-type", "")
            if (response.status_code in NO_STREAM_STATUSES and not _names_the_job(response)) \
                    or response.status_code >= 500:
                raise EventsUnavailable(f"{response.status_code} from {url}")
            if response.is_error:
                response.read()
                raise error_for(response)
            if not content_type.startswith(EVENT_STREAM):
                raise EventsUnavailable(f"{url} answered {content_type or 'no content type'}, not an event stream")
            for message in parse_stream(response.iter_lines()):
                yield None if message.data is None else decode(message)

    def _follow_events(self, job: Job, deadline: float | None, timeout: float | None,
                       on_update: Callable[[Job], None] | None,
                       on_event: Callable[[dict[str, Any]], None] | None) -> Job:
        """Follow the stream to the job's end, reconnecting after the last event seen; the final job record."""
        last_id, failures = None, 0
        while True:
            remaining = None if deadline is None else deadline - time.monotonic()
            if remaining is not None and remaining <= 0:
                raise WaitTimeout(f"job {job.id}", timeout or 0.0, job)
            read_timeout = None if remaining is None else max(min(remaining, self._http.timeout.read or remaining),
                                                               0.05)
            try:
                for event in self.iter_events(job.id, last_id, read_timeout):
                    if event is not None:
                        last_id, failures = event["id"], 0
                        job = apply_event(job, event)
                        if on_event is not None:
                            on_event(event)
                        if on_update is not None:
                            on_update(job)
                        if is_terminal(event):
                            return self.get_job(job.id)
                    if deadline is not None and time.monotonic() > deadline:
                        raise WaitTimeout(f"job {job.id}", timeout or 0.0, job)
            except httpx.TransportError:
                pass  # dropped or timed out: resume after `last_id` (the deadline is checked above)
            failures += 1
            if failures >= self.retry.attempts:
                raise EventsUnavailable(f"the event stream of job {job.id} broke {failures} times")
            time.sleep(self.retry.delay(failures))

    # ---- localize ----------------------------------------------------------------------------------------------

    def localize(self, job_id: str, *images: str | os.PathLike[str] | bytes | tuple[str, bytes],
                 batch: int = LOCALIZE_BATCH) -> Localization:
        """POST /v1/regressors/{id}/localize: the camera pose and covariance of each image from the job's exported
        regressor (a train_regressor or pipeline job).

        Each image is a file path, the encoded bytes (named image-0, image-1...) or a `(name, bytes)` pair. They
        go as multipart requests of at most `batch` images; the answers come back as one `Localization`, in order.
        A bad image raises `InvalidRequest` whose `detail` names every bad file of its request.
        """
        if not images:
            raise ValueError("localize: give at least one image")
        if batch < 1:
            raise ValueError(f"batch: must be >= 1, got {batch}")
        parts = [_image_part(image, index) for index, image in enumerate(images)]
        answers = []
        for start in range(0, len(parts), batch):
            chunk = parts[start : start + batch]
            # A pure function of the images: repeating it is harmless.
            response = self.request("POST", f"/v1/regressors/{_segment(job_id)}/localize", repeatable=True,
                                    args=lambda chunk=chunk: {"files": [("images", part) for part in chunk]})
            answers.append(Localization.model_validate_json(response.content))
        if len(answers) == 1:
            return answers[0]
        return Localization(job_id=answers[0].job_id, model=answers[0].model,
                            images=[image for answer in answers for image in answer.images],
                            seconds=sum(answer.seconds for answer in answers))

    # ---- artifacts ---------------------------------------------------------------------------------------------

    def list_artifacts(self, job_id: str, limit: int = ARTIFACT_PAGE, after: str | None = None) -> ArtifactList:
        """GET /v1/jobs/{id}/artifacts: one page of the job's outputs, sorted by key, after the key `after`."""
        return self._get(f"/v1/jobs/{_segment(job_id)}/artifacts", ArtifactList, {"limit": limit, "after": after})

    def iter_artifacts(self, job_id: str, page: int = ARTIFACT_PAGE) -> Iterator[Artifact]:
        """Every artifact of the job, following `next_after`."""
        after = None
        while True:
            listing = self.list_artifacts(job_id, page, after)
            yield from listing.items
            if listing.next_after is None:
                return
            after = listing.next_after

    def artifact_url(self, key: str) -> str:
        """The API's streaming endpoint of an artifact key (`jobs/{id}/...`)."""
        return str(self._url(f"/v1/artifacts/{key}"))

    def read_artifact(self, artifact: Artifact | str) -> bytes:
        """The whole content of a (small) artifact: an `Artifact`, or a key under `jobs/`."""
        url = artifact.url if isinstance(artifact, Artifact) else self.artifact_url(artifact)
        return self.request("GET", url, repeatable=True).content

    def download(self, artifact: Artifact | str, dest: str | os.PathLike[str], *, resume: bool = True,
                 on_progress: ProgressCallback | None = None) -> Path:
        """Download an artifact (an `Artifact`, or a key under `jobs/`) to `dest`, resuming `<dest>.part`.

        Presigned URLs are fetched without the API key. A broken connection or a 503 resumes where the partial
        ends (with the policy's backoff). Returns `dest`; `DownloadError` when the size comes out wrong.
        """
        url = artifact.url if isinstance(artifact, Artifact) else self.artifact_url(artifact)
        expected = artifact.size if isinstance(artifact, Artifact) else None
        partial = PartialFile(Path(dest))
        if not resume:
            partial.discard()
        for attempt in range(1, self.retry.attempts + 1):
            last = attempt == self.retry.attempts
            try:
                outcome = self._download_once(url, partial, expected, on_progress, retry=not last)
            except httpx.TransportError as exc:
                if last:
                    raise TransportError("GET", url, exc) from exc
                time.sleep(self.retry.delay(attempt))
                continue
            if outcome == "done":
                return partial.finish()
            if outcome == "retry_after":
                time.sleep(self.retry.delay(attempt))
        raise DownloadError(f"{Path(dest).name}: not complete after {self.retry.attempts} tries")

    def _download_once(self, url: str, partial: PartialFile, expected: int | None,
                       on_progress: ProgressCallback | None, retry: bool) -> str:
        """One GET of the rest of the object: "done", "again" (at once) or "retry_after" (after a wait)."""
        with self._http.stream("GET", url, headers=range_headers(partial)) as response:
            if response.status_code == 416:
                response.read()
                if unsatisfied_total(response) == partial.size():
                    return "done"  # the partial already holds the whole object
                partial.discard()
                return "again"
            if response.status_code in self.retry.retry_statuses and retry:
                response.read()
                return "retry_after"
            if response.is_error:
                response.read()
                raise error_for(response)
            write_body(response, partial, expected, on_progress)
            total = expected if expected is not None else total_of(response)
        size = partial.size()
        if total is not None and size > total:
            partial.discard()
            raise DownloadError(f"{partial.dest.name}: {size} bytes received, the artifact has {total}")
        return "again" if total is not None and size < total else "done"


def _names_the_job(response: httpx.Response) -> bool:
    """Whether a 404 is the API's own `not_found` of the job (the route exists), not a missing route."""
    if response.status_code != 404:
        return False
    response.read()
    try:
        body = response.json()
    except ValueError:
        return False
    message = body.get("error", {}).get("message", "") if isinstance(body, dict) else ""
    return isinstance(message, str) and message.startswith("no job with id")


def _image_part(image: str | os.PathLike[str] | bytes | tuple[str, bytes], index: int) -> tuple[str, bytes, str]:
    """(file name, bytes, media type) of one image given to `localize`."""
    if isinstance(image, bytes | bytearray | memoryview):
        name, data = f"image-{index}", bytes(image)
    elif isinstance(image, tuple):
        name, data = str(image[0]), bytes(image[1])
    else:
        path = Path(image)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such image file")
        name, data = path.name, path.read_bytes()
    return name, data, IMAGE_MEDIA_TYPES.get(Path(name).suffix.lower(), "application/octet-stream")


def _segment(value: str) -> str:
    """An id as one URL path segment (a `/` in it cannot address another route)."""
    if not value or "/" in value or value in (".", ".."):
        raise ValueError(f"{value!r}: not a valid id")
    return value


def zip_folder(folder: Path, out: BinaryIO) -> None:
    """Write every file under `folder` into `out` as a zip, paths relative to `folder`, then rewind `out`."""
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as archive:
        for path in sorted(folder.rglob("*")):
            if path.is_file():
                archive.write(path, path.relative_to(folder).as_posix())
    out.seek(0)
