"""schemathesis against the API's own OpenAPI document, served by a real uvicorn: at least 1,000 generated
requests (valid and invalid bodies, parameters and headers) sent with the API keys of two owners in turn, and
hand-made hostile ones (NUL bytes in every path, query and header parameter, numbers of 4,301 digits in every
query and header parameter); not one answer is a 5xx. Every 4xx names its problem in the error body, and every
status of a generated request is one the route documents. Owner B's key never sees owner A's records: no answer
to B holds A's ids, and B's requests naming A's ids answer 404."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

from services.db import Database, Job, JobStage, Scene
from services.storage import LocalStore
from services.storage.keys import checkpoint_key

pytestmark = pytest.mark.slow

MIN_CASES = 1000
EXAMPLES_PER_MODE = 60
"""Per operation and generation mode: 15 operations x 2 modes x 60 = 1,800 at most; operations with few distinct
inputs (the health probes have none) run fewer, and so the total is counted and checked (1,562 when written, in
72 s on the 2-core development machine)."""
HUGE_NUMBER = "9" * 4301
"""One digit past what Python's int() converts by default (4,300 digits)."""
NUL = "a\x00b"
HOSTILE_HEADERS = {"range": f"bytes=0-{HUGE_NUMBER}", "if-range": HUGE_NUMBER, "last-event-id": HUGE_NUMBER,
                   "idempotency-key": HUGE_NUMBER}
"""Headers sent on every operation too, whether it reads them or not."""
ID_PARAMETERS = ("job_id", "scene_id", "key")


@dataclass
class Tenants:
    """Two owners' keys and owner A's records, which B must never see."""

    keys: tuple[str, str]
    """Owner A's key, owner B's key."""
    a_ids: dict[str, str]
    """A's records by path parameter."""
    a_marks: tuple[str, ...]
    """Strings of A's records that no answer to B may hold."""
    problems: list = field(default_factory=list)

    def check(self, label: str, mode: str, key: str, case, response, documented: set[str] | None,
              sent_a_ids: bool = False) -> None:
        """Record what is wrong with `response`; a request that itself named A's ids may have them echoed in the
        error, so only A's names count then."""
        marks = [mark for mark in self.a_marks if not (sent_a_ids and mark in self.a_ids.values())]
        if documented is not None and str(response.status_code) not in documented:
            self.problems.append((label, mode, response.status_code, "status not in the route's documented "
                                  f"responses {sorted(documented)}", case.as_curl_command()))
        if response.status_code >= 500:
            self.problems.append((label, mode, response.status_code, case.as_curl_command(), response.text))
        elif response.status_code >= 400 and "application/json" in response.headers.get("content-type", ""):
            error = response.json().get("error", {})
            if not (error.get("code") and error.get("message")):
                self.problems.append((label, mode, response.status_code, "no error.code/message", response.text))
        if key == self.keys[1] and any(mark in response.text for mark in marks):
            self.problems.append((label, mode, response.status_code, "owner B saw owner A's record", response.text))


def run_operation(operation, mode: GenerationMode, base_url: str, tenants: Tenants) -> int:
    """Send up to EXAMPLES_PER_MODE cases of `operation`, with A's and B's keys in turn; the number sent."""
    sent = 0
    documented = set(operation.definition.raw["responses"])

    @settings(max_examples=EXAMPLES_PER_MODE, deadline=None, derandomize=True, database=None,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=operation.as_strategy(generation_mode=mode))
    def check(case) -> None:
        nonlocal sent
        key = tenants.keys[sent % 2]
        response = case.call(base_url=base_url, headers={"Authorization": f"Bearer {key}"}, timeout=30)
        sent += 1
        tenants.check(operation.label, mode.value, key, case, response, documented)

    try:
        check()
    except Unsatisfiable:  # nothing to make invalid: an operation without parameters or body has no negative case
        assert mode == GenerationMode.NEGATIVE, operation.label
    return sent


def hostile_cases(operation, tenants: Tenants) -> list[tuple[str, object]]:
    """(what, case) pairs: NUL in each parameter, huge numbers in each query and header parameter and in the
    HOSTILE_HEADERS, and (for operations naming ids) owner A's ids."""
    parameters = [(parameter.location, parameter.name) for parameter in operation.iter_parameters()]
    paths = {name: "x" for location, name in parameters if location == "path"}
    cases = []
    for location, name in parameters:
        values = [NUL] if location == "path" else [NUL, HUGE_NUMBER]
        for value in values:
            where = {"path": "path_parameters", "query": "query", "header": "headers"}.get(location)
            if where is None:
                continue
            chosen = {**paths, name: value} if location == "path" else {name: value}
            extra = {} if location == "path" else {"path_parameters": paths}
            cases.append((f"{location} {name}={value[:8]!r}", operation.Case(**{where: chosen}, **extra)))
    cases.append(("hostile headers", operation.Case(path_parameters=paths, headers=dict(HOSTILE_HEADERS))))
    if paths and set(paths) <= set(ID_PARAMETERS):
        cases.append(("owner A's ids", operation.Case(path_parameters={name: tenants.a_ids[name] for name in paths})))
    return cases


@pytest.fixture(scope="module")
def tenants(secure_api) -> Tenants:
    server = secure_api.server
    a_key = server.create_key("schemathesis-a", owner="schemathesis-a")
    b_key = server.create_key("schemathesis-b", owner="schemathesis-b")
    db = Database(server.database_url)
    try:
        with db.session() as session:
            scene = Scene(name="alice-private-scene", format="nerfstudio", archive_key="scenes/x/archive.zip",
                          archive_kind="zip", archive_bytes=1, archive_members=1, validation_status="valid",
                          owner="schemathesis-a")
            session.add(scene)
            session.flush()
            job = Job(kind="train_regressor", scene_id=scene.id, request={}, request_hash="", state="succeeded",
                      owner="schemathesis-a", stages=[JobStage(position=0, name="train_regressor", state="succeeded")])
            session.add(job)
            session.flush()
            scene_id, job_id = scene.id, job.id
    finally:
        db.dispose()
    key = checkpoint_key(job_id, "model.json")
    LocalStore(server.workdir / "storage").put_bytes(key, b'{"alice-private-artifact": 1}')
    return Tenants(keys=(a_key, b_key), a_ids={"job_id": job_id, "scene_id": scene_id, "key": key},
                   a_marks=(scene_id, job_id, "alice-private"))


def test_generated_requests_never_get_a_5xx(secure_api, tenants):
    base_url = secure_api.server.base_url
    schema = schemathesis.openapi.from_url(f"{base_url}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 12
    sent = sum(run_operation(operation, mode, base_url, tenants)
               for operation in operations for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE))
    hostile: Counter = Counter()
    for operation in operations:
        for what, case in hostile_cases(operation, tenants):
            key = tenants.keys[1]
            response = case.call(base_url=base_url, headers={"Authorization": f"Bearer {key}"}, timeout=30)
            hostile[response.status_code] += 1
            if what.startswith("path ") and NUL in case.path_parameters.values():
                assert response.status_code == 422, (operation.label, what, response.text)  # the API's edge
            # A NUL in a header may be refused by uvicorn itself (400, before the app), so documented statuses
            # are not asserted for these; everything else is.
            tenants.check(operation.label, what, key, case, response, None, sent_a_ids=what == "owner A's ids")
            if what == "owner A's ids":
                # Looked up as B: not found (a route that reads its body first may refuse that body first).
                assert response.status_code in (404, 415), (operation.label, response.status_code, response.text)
    assert tenants.problems == [], '\n'.join(map(str, tenants.problems))
    assert sent >= MIN_CASES
    assert hostile.total() >= 2 * len(operations)
    print(f"{sent} generated and {hostile.total()} hostile requests ({dict(sorted(hostile.items()))} by status) over "
          f"{len(operations)} operations, two owners, no 5xx")
