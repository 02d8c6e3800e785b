"""The OpenAPI document is the step's contract: schemathesis generates requests from it alone,
against a real service process (toy bundle), with and without a bearer token, and every answer
must be documented (status, content type, body schema, headers) and never a server error. The
document must let it reach the success path: accepted steps > 0."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import positive_data_acceptance

from clients.launch import ServiceProcess
from tests.conftest import TOY

pytestmark = pytest.mark.timeout(300)

EXAMPLES = 60
"""Per operation and run: bounded, so the suite stays quick."""


def _encoded_floats(body: object) -> bool:
    """Whether a step body carries a float array in the {dtype, shape, data} form: its bytes may
    decode to NaN or to values outside the input's range, which JSON Schema cannot say of base64
    data, so such a schema-valid body may rightly be refused (422) and the positive-data check
    does not apply to it. Every other check does."""
    if not isinstance(body, dict) or not isinstance(body.get("observation"), dict):
        return False
    return any(isinstance(v, dict) and v.get("dtype") in ("float32", "float64")
               for v in body["observation"].values())


def _refused_for_load(response: object) -> bool:
    """503 `overloaded` is admission control at work (a loaded machine cannot meet a 10 ms
    deadline), documented with its Retry-After: not a server error."""
    if getattr(response, "status_code", 0) != 503:
        return False
    try:
        return response.json()["error"]["code"] == "overloaded"  # type: ignore[attr-defined]
    except (ValueError, KeyError, TypeError):
        return False


def _fuzz(url: str, headers: dict[str, str]) -> Counter[tuple[str, str, int]]:
    schema = schemathesis.openapi.from_url(f"{url}/openapi.json", headers=headers)
    seen: Counter[tuple[str, str, int]] = Counter()
    for result in schema.get_all_operations():
        op = result.ok()

        @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
                  suppress_health_check=list(HealthCheck))
        @given(case=op.as_strategy())
        def run(case: schemathesis.Case) -> None:
            response = case.call(base_url=url, headers=headers)
            seen[(case.method, case.operation.path, response.status_code)] += 1
            skip = [positive_data_acceptance] if _encoded_floats(case.body) else []
            if _refused_for_load(response):
                skip.append(not_a_server_error)
            case.validate_response(response, headers=headers, excluded_checks=skip)
            assert response.status_code < 500 or _refused_for_load(response), response.text

        run()
    return seen


def _check(seen: Counter[tuple[str, str, int]]) -> None:
    accepted = sum(n for (m, p, code), n in seen.items() if p == "/step" and code == 200)
    print(f"fuzzed {sum(seen.values())} cases, {accepted} accepted steps:",
          dict(sorted(seen.items())))  # shown with -s; docs/results/reliability.md quotes it
    assert accepted > 0, seen
    assert all(code < 500 or code == 503 for (_, _, code) in seen), seen


def test_fuzzed_requests_meet_the_document(tmp_path: Path) -> None:
    with ServiceProcess(TOY, log_dir=tmp_path, extra_args=["--max-episodes", "100000"]) as svc:
        _check(_fuzz(svc.url, {}))


def test_fuzzed_requests_meet_the_document_with_a_token(tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text("fuzz-token-123")
    with ServiceProcess(TOY, log_dir=tmp_path / "audit",
                        extra_args=["--token-file", str(token), "--max-episodes", "100000"]) as svc:
        _check(_fuzz(svc.url, {"Authorization": "Bearer fuzz-token-123"}))
