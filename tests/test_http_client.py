"""The thin HTTP client's retry of a step refused as overloaded: sent again after the service's
Retry-After, at most `overload_retries` times, and never for other refusals."""

from __future__ import annotations

import httpx
import pytest

from clients.http import HttpClient, ServiceError
from service.wire.codec import encode_body
from service.wire.names import JSON_TYPE


def _client(statuses: list[int], retries: int) -> tuple[HttpClient, list[int]]:
    seen: list[int] = []

    def handle(request: httpx.Request) -> httpx.Response:
        status = statuses[min(len(seen), len(statuses) - 1)]
        seen.append(status)
        if status == 200:
            body = {"episode_id": "e", "t": 0, "action": [0.0, 0.0]}
        else:
            code = "overloaded" if status == 503 else "bad_request"
            body = {"error": {"code": code, "message": "no", "field": None}}
        return httpx.Response(status, content=encode_body(body, JSON_TYPE),
                              headers={"content-type": JSON_TYPE, "retry-after": "0"})

    c = HttpClient("http://service.invalid", overload_retries=retries)
    c.http = httpx.Client(base_url="http://service.invalid", transport=httpx.MockTransport(handle))
    return c, seen


def test_an_overloaded_step_is_sent_again_until_answered() -> None:
    c, seen = _client([503, 503, 200], retries=5)
    assert c.step("e", 0, {"state": [0.0, 0.0]}, [0.0, 0.0])["t"] == 0
    assert seen == [503, 503, 200]


def test_retries_are_bounded_and_off_by_default() -> None:
    c, seen = _client([503], retries=2)
    with pytest.raises(ServiceError, match="503 overloaded"):
        c.step("e", 0, {"state": [0.0, 0.0]}, [0.0, 0.0])
    assert seen == [503, 503, 503]
    c, seen = _client([503, 200], retries=0)
    with pytest.raises(ServiceError):
        c.step("e", 0, {"state": [0.0, 0.0]}, [0.0, 0.0])
    assert seen == [503]


def test_other_refusals_are_not_retried() -> None:
    c, seen = _client([400, 200], retries=5)
    with pytest.raises(ServiceError, match="400"):
        c.step("e", 0, {"state": [0.0, 0.0]}, [0.0, 0.0])
    assert seen == [400]
