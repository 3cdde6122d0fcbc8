"""schemathesis against the API's own OpenAPI document, served by a real uvicorn: at least 1,000 generated
requests (valid and invalid bodies, parameters and headers, with the API key), and not one answer is a 5xx.
Every 4xx names its problem in the error body, and every status is one the route documents."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode

pytestmark = pytest.mark.slow

MIN_CASES = 1000
EXAMPLES_PER_MODE = 60
"""Per operation and generation mode: 13 operations x 2 modes x 60 = 1,560 at most; operations with few distinct
inputs (the health probes have none) run fewer, and so the total is counted and checked."""


def run_operation(operation, mode: GenerationMode, base_url: str, key: str, problems: list) -> int:
    """Send up to EXAMPLES_PER_MODE cases of `operation`; the number sent."""
    sent = 0
    documented = set(operation.definition.raw["responses"])

    @settings(max_examples=EXAMPLES_PER_MODE, deadline=None, derandomize=True, database=None,
              phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    @given(case=operation.as_strategy(generation_mode=mode))
    def check(case) -> None:
        nonlocal sent
        response = case.call(base_url=base_url, headers={"Authorization": f"Bearer {key}"}, timeout=30)
        sent += 1
        if str(response.status_code) not in documented:  # the OpenAPI document lists what each route answers
            problems.append((operation.label, mode.value, response.status_code, "status not in the route's "
                             f"documented responses {sorted(documented)}", case.as_curl_command()))
        if response.status_code >= 500:
            problems.append((operation.label, mode.value, response.status_code, case.as_curl_command(), response.text))
        elif response.status_code >= 400 and "application/json" in response.headers.get("content-type", ""):
            error = response.json().get("error", {})
            if not (error.get("code") and error.get("message")):
                problems.append((operation.label, mode.value, response.status_code, "no error.code/message",
                                 response.text))

    try:
        check()
    except Unsatisfiable:  # nothing to make invalid: an operation without parameters or body has no negative case
        assert mode == GenerationMode.NEGATIVE, operation.label
    return sent


def test_generated_requests_never_get_a_5xx(secure_api):
    base_url = secure_api.server.base_url
    schema = schemathesis.openapi.from_url(f"{base_url}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 12
    problems: list = []
    sent = sum(run_operation(operation, mode, base_url, secure_api.key, problems)
               for operation in operations for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE))
    assert problems == [], '\n'.join(map(str, problems))
    assert sent >= MIN_CASES
    print(f"{sent} generated requests over {len(operations)} operations, no 5xx")
