"""A thin HTTP client of the service: the wire schema from `service.wire.schema` and the routes from
`service.wire.names`, nothing else.

Like openpi's client package, it knows the protocol and not the filter: a controller sends its
observation and nominal action and gets back the action to execute.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from typing import Any

import httpx
import numpy as np

from service.wire.codec import decode_body, encode_body
from service.wire.names import (
    EPISODE_HEADER,
    JSON_TYPE,
    MSGPACK_TYPE,
    ROUTE_IMAGINATION,
    ROUTE_MODEL,
    ROUTE_READY,
    ROUTE_STEP,
    episode_route,
)
from service.wire.schema import encode_array


class ServiceError(RuntimeError):
    """The service refused a request; `status` and `code` come from its error body."""

    def __init__(self, status: int, code: str, message: str, field: str | None) -> None:
        super().__init__(f"{status} {code}: {message}" + (f" (field {field})" if field else ""))
        self.status, self.code, self.message, self.field = status, code, message, field


def _wire(x: np.ndarray | list | Any, packed: bool, binary: bool) -> Any:
    a = np.asarray(x)
    if packed or a.dtype == np.uint8:
        return encode_array(a, binary=binary)
    return a.tolist()


class HttpClient:
    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        timeout: float = 5.0,
        msgpack: bool = False,
        packed_arrays: bool = False,
        overload_retries: int = 0,
        max_retry_wait: float = 2.0,
    ) -> None:
        """`overload_retries`: how often a step refused with 503 `overloaded` is sent again after
        the service's Retry-After (capped at `max_retry_wait` seconds); a refused step changed
        no state, so sending it again is safe."""
        if overload_retries < 0:
            raise ValueError(f"overload_retries must be >= 0, got {overload_retries}")
        self.overload_retries, self.max_retry_wait = overload_retries, max_retry_wait
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.http = httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=timeout)
        self.content_type = MSGPACK_TYPE if msgpack else JSON_TYPE
        self.packed_arrays = packed_arrays

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> HttpClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _check(self, r: httpx.Response) -> Any:
        data = decode_body(r.content, r.headers.get("content-type"))
        if r.status_code >= 400:
            err = data.get("error", {}) if isinstance(data, dict) else {}
            raise ServiceError(r.status_code, err.get("code", "error"),
                               err.get("message", r.text), err.get("field"))
        return data

    def step(
        self,
        episode_id: str,
        t: int,
        observation: Mapping[str, Any],
        nominal_action: Any,
        *,
        executed_action: Any | None = None,
        filter: str | None = None,
        obs_age: int | None = None,
        fence: Mapping[str, Any] | None = None,
    ) -> dict[str, Any]:
        """`fence`: the owner and epoch of the last answer the robot accepted (a worker that
        holds the episode at a lower epoch restarts it rather than resume a stale state)."""
        binary = self.content_type == MSGPACK_TYPE
        body: dict[str, Any] = {
            "episode_id": episode_id,
            "t": t,
            "observation": {
                k: _wire(v, self.packed_arrays, binary) for k, v in observation.items()
            },
            "nominal_action": np.asarray(nominal_action, dtype=float).tolist(),
        }
        if executed_action is not None:
            body["executed_action"] = np.asarray(executed_action, dtype=float).tolist()
        if filter is not None:
            body["filter"] = filter
        if obs_age is not None:
            body["obs_age"] = int(obs_age)
        if fence is not None:
            body["fence"] = {"owner": str(fence["owner"]), "epoch": int(fence["epoch"])}
        content = encode_body(body, self.content_type)
        headers = {"content-type": self.content_type, "accept": self.content_type,
                   EPISODE_HEADER: episode_id}
        for attempt in range(self.overload_retries + 1):
            r = self.http.post(ROUTE_STEP, content=content, headers=headers)
            if r.status_code != 503 or attempt == self.overload_retries:
                break
            try:
                wait = float(r.headers.get("retry-after", "1"))
            except ValueError:
                wait = 1.0
            time.sleep(min(max(wait, 0.0), self.max_retry_wait))
        return self._check(r)

    def end(self, episode_id: str) -> dict[str, Any]:
        return self._check(self.http.post(episode_route(episode_id, end=True),
                                          headers={EPISODE_HEADER: episode_id}))

    def episode(self, episode_id: str) -> dict[str, Any]:
        return self._check(self.http.get(episode_route(episode_id),
                                         headers={EPISODE_HEADER: episode_id}))

    def imagination(self, episode_id: str) -> dict[str, Any]:
        """GET /episodes/{id}/imagination: the last step's decoded nominal and worst-case
        imaginations (images as {"dtype", "shape", "data": base64})."""
        return self._check(self.http.get(ROUTE_IMAGINATION.format(episode_id=episode_id),
                                         headers={EPISODE_HEADER: episode_id}))

    def model(self) -> dict[str, Any]:
        return self._check(self.http.get(ROUTE_MODEL))

    def ready(self) -> bool:
        try:
            return self.http.get(ROUTE_READY).status_code == 200
        except httpx.TransportError:
            return False
