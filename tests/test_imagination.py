"""GET /episodes/{id}/imagination: the decoded nominal and worst-case imaginations."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from envs.dubins import DubinsConfig, render_state
from service.wire.schema import decode_array, encode_array
from tests.conftest import step_body

pytestmark = pytest.mark.sim


def _dubins_step(client: TestClient, eid: str, t: int, filt: str, x: float) -> dict:
    state = np.array([x, 0.05, 0.0])
    body = {"episode_id": eid, "t": t, "filter": filt,
            "observation": {"image": encode_array(render_state(state, DubinsConfig())),
                            "heading": [1.0, 0.0]},
            "nominal_action": [0.0]}
    r = client.post("/step", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def test_pessimistic_step_has_a_worst_case_picture(make_client: Callable[..., TestClient],
                                                    dubins_tiny_bundle: Path) -> None:
    c = make_client(bundle=dubins_tiny_bundle)
    for t in range(3):
        _dubins_step(c, "img-p", t, "pessimistic", -1.2 + 0.05 * t)
    r = c.get("/episodes/img-p/imagination")
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["t"] == 2 and d["radius"] > 0
    nominal = decode_array(d["nominal"]["image"], "image")
    worst = decode_array(d["worst"]["image"], "image")
    assert nominal.shape == worst.shape == (64, 64, 3) and nominal.dtype == np.uint8
    assert not np.array_equal(nominal, worst)  # the worst point of the ball is elsewhere
    assert d["pessimistic_value"] <= d["value"]


def test_latentsafe_has_no_worst_case(make_client: Callable[..., TestClient],
                                      dubins_tiny_bundle: Path) -> None:
    c = make_client(bundle=dubins_tiny_bundle)
    _dubins_step(c, "img-l", 0, "latentsafe", -1.2)
    d = c.get("/episodes/img-l/imagination").json()
    assert d["worst"] is None
    assert decode_array(d["nominal"]["image"], "image").shape == (64, 64, 3)


def test_errors(client: TestClient) -> None:
    assert client.get("/episodes/nosuch/imagination").status_code == 404
    assert client.post("/step", json=step_body("toy-1")).status_code == 200
    r = client.get("/episodes/toy-1/imagination")  # the toy bundle has no decoder
    assert r.status_code == 404 and r.json()["error"]["code"] == "no_decoder"
    assert client.get("/episodes/bad%20id/imagination").status_code in (400, 422)
