"""The HTTP transport: clients.http.HttpClient behind the Transport interface.

Submitted steps go through one worker thread, in order: a step that missed its deadline is
still in flight when the loop moves on, and the next request must not overtake it (the service
would refuse the older one as stale) nor share the connection pool with it from another thread.
A blocking call with nothing in flight runs on the caller's thread instead (a thread hop costs
about a millisecond on a busy 2-core machine). Use one transport from one control thread.

A step still waiting for the thread when a newer step of its episode was submitted is not sent
at all (its Pending fails with TransportError): its tick is over, and behind a request stuck on
a frozen worker (until the proxy cuts it) the queued ticks would otherwise reach the next
worker one after another, each already too late, instead of the current tick at once.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

import httpx

from clients.http import HttpClient
from clients.transport.base import Pending, Transport, TransportError

T = TypeVar("T")


class HttpTransport(Transport):
    name = "http"

    def __init__(self, client: HttpClient | str, *, timeout: float = 30.0,
                 own: bool | None = None, **kw: Any) -> None:
        """Wrap a client, or build one on a URL (keywords go to HttpClient). close() closes
        the client too if it was built here, or if `own` says so."""
        built = not isinstance(client, HttpClient)
        self.owns_client = built if own is None else own
        self.client = HttpClient(client, timeout=timeout, **kw) if built else client
        self.timeout = timeout
        self.url = str(self.client.http.base_url)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="skeptic-http")
        self._inflight = 0
        self._count = threading.Lock()
        self._latest: dict[str, int] = {}
        """Per episode, the sequence number of the newest submitted step."""
        self._seq = 0

    def _call(self, fn: Callable[[], T]) -> T:
        try:
            return fn()
        except httpx.HTTPError as e:
            raise TransportError(f"HTTP {self.url}: {type(e).__name__}: {e}") from e

    def _send(self, request: Mapping[str, Any]) -> dict[str, Any]:
        return self._call(lambda: self.client.step(
            request["episode_id"], int(request["t"]), request["observation"],
            request["nominal_action"], executed_action=request.get("executed_action"),
            filter=request.get("filter"), obs_age=request.get("obs_age"),
            fence=request.get("fence")))

    def submit(self, request: Mapping[str, Any]) -> Pending:
        pending = Pending()
        req = dict(request)
        eid = str(req["episode_id"])
        with self._count:
            self._seq += 1
            seq = self._latest[eid] = self._seq

        def send() -> dict[str, Any]:
            with self._count:
                superseded = self._latest.get(eid) != seq
            if superseded:
                raise TransportError(f"step t = {req['t']} superseded before it was sent")
            return self._send(req)

        def done(f: Future[dict[str, Any]]) -> None:
            with self._count:
                self._inflight -= 1
            e = f.exception()
            if e is None:
                pending.set_result(f.result())
            else:
                pending.set_error(e)

        with self._count:
            self._inflight += 1
        self._pool.submit(send).add_done_callback(done)
        return pending

    def _idle(self) -> bool:
        with self._count:
            return self._inflight == 0

    def step(self, request: Mapping[str, Any], timeout: float | None = None) -> dict[str, Any]:
        if timeout is None and self._idle():
            return self._send(request)  # the client's own timeout applies
        return super().step(request, timeout)

    def _sync(self, fn: Callable[[], T]) -> T:
        if self._idle():
            return self._call(fn)
        return self._pool.submit(self._call, fn).result()

    def end(self, episode_id: str) -> dict[str, Any]:
        return self._sync(lambda: self.client.end(episode_id))

    def model(self) -> dict[str, Any]:
        return self._sync(self.client.model)

    def episode(self, episode_id: str) -> dict[str, Any]:
        return self._sync(lambda: self.client.episode(episode_id))

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
        if self.owns_client:
            self.client.close()
