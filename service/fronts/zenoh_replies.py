"""What the zenoh endpoint answers, and how: replies, error replies and publications, and the
queryables that are not steps (the model, health, an episode, its end).

Errors are always the JSON error body of HTTP, `{"error": {"code", "message", "field"}}`, plus
`"status"` (the HTTP status), sent as an error reply on queries and on `action` for the pub/sub
path (with `episode_id` and `t` when the request let them be read), so that a client never waits
for an answer that will not come. Every token check and every refusal's words are the step
front's (service/fronts/step_front.py), with the token as the zenoh attachment.
"""

from __future__ import annotations

import json
import re
from typing import Any

import zenoh

from service.fronts.runtime import Runtime
from service.fronts.step_front import StepFront, queue_full, refusal_json, unauthorized
from service.fronts.zenoh_session import STEP_CONGESTION, ZenohSettings, payload_of
from service.wire.codec import content_type_of, decode_body, encode_body
from service.wire.errors import ProtocolError
from service.wire.names import EPISODE_ID_PATTERN, JSON_TYPE, MSGPACK_TYPE

ATTACHMENT = "the zenoh attachment"
"""Where a zenoh client presents its token (what a 401 says)."""


def error_json(e: ProtocolError, **ids: Any) -> bytes:
    """The wire's error body with the status and, when the request let them be read, its ids."""
    return refusal_json(e, status=e.status, **{k: v for k, v in ids.items() if v is not None})


def _peek_ids(payload: bytes) -> dict[str, Any]:
    """episode_id and t of a refused request, when it can be read at all."""
    try:
        if content_type_of(None, payload) == MSGPACK_TYPE:
            data = decode_body(payload, MSGPACK_TYPE)
        else:  # leniently: a NaN refused by the parser should not hide the ids
            data = json.loads(payload, parse_constant=lambda _: None)
    except Exception:
        return {}
    if not isinstance(data, dict):
        return {}
    eid, t = data.get("episode_id"), data.get("t")
    return {"episode_id": eid if isinstance(eid, str) else None,
            "t": t if isinstance(t, int) and not isinstance(t, bool) else None}


class Replies:
    """The zenoh endpoint's answers (a part of `ZenohEndpoint`, which holds the state below)."""

    runtime: Runtime
    front: StepFront
    settings: ZenohSettings
    fleet: Any
    worker_id: str | None
    _session: zenoh.Session | None
    _action: Any
    _diagnostics: Any
    _episode_key: re.Pattern[str]

    def _authorized(self, attachment: zenoh.ZBytes | None) -> bool:
        return self.front.client_of(payload_of(attachment))[0]

    def _client(self, attachment: zenoh.ZBytes | None) -> str | None:
        return self.front.client_of(payload_of(attachment))[1]

    def _reply_err(self, query: zenoh.Query, e: BaseException, **ids: Any) -> None:
        e = self.front.refused(e, "a zenoh request")
        query.reply_err(error_json(e, **ids), encoding=zenoh.Encoding.APPLICATION_JSON)

    def _reply(self, query: zenoh.Query, key: str, data: Any, ctype: str = JSON_TYPE) -> None:
        query.reply(key, encode_body(data, ctype), encoding=ctype, express=True)

    def _put(self, key: str, body: bytes, encoding: str, publisher: Any) -> None:
        if publisher is not None:
            publisher.put(body, encoding=encoding)
        else:
            assert self._session is not None
            self._session.put(key, body, encoding=encoding, express=True,
                              congestion_control=STEP_CONGESTION)

    def _publish_error(self, e: BaseException, payload: bytes, base: str) -> None:
        e = self.front.refused(e, "a zenoh request")
        self._put(f"{base}/action", error_json(e, **_peek_ids(payload)), JSON_TYPE, self._action)

    def _publish_diagnostics(self, r: dict[str, Any], base: str) -> None:
        """For monitors: JSON whatever the request's encoding (a retry publishes again)."""
        d = {"episode_id": r["episode_id"], "t": r["t"], "intervened": r["intervened"],
             "source": r["source"], **r["diagnostics"]}
        self._put(f"{base}/diagnostics", encode_body(d), JSON_TYPE,
                  self._diagnostics)

    def _overloaded_query(self, query: zenoh.Query) -> None:
        self._reply_err(query, queue_full(self.settings.max_pending))

    def _model_query(self, query: zenoh.Query) -> None:
        if not self._authorized(query.attachment):
            self._reply_err(query, unauthorized(ATTACHMENT))
            return
        self._reply(query, str(query.key_expr), self.runtime.model_info())

    def _health_query(self, query: zenoh.Query) -> None:
        rt = self.runtime
        ok, why = rt.health()
        if not ok:
            self._reply_err(query, ProtocolError(503, "not_ready", why))
            return
        if rt.tokens is not None and self._client(query.attachment) is None:
            self._reply(query, str(query.key_expr), {"status": "ready"})
            return
        info: dict[str, Any] = {"status": "ready", "bundle": rt.bundle.name,
                                "episodes": len(rt.store)}
        if self.fleet is not None:
            info |= {"fleet": self.settings.fleet, "worker": self.worker_id,
                     "shards": sorted(self.fleet.serving)}
        self._reply(query, str(query.key_expr), info)

    def _episode_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        m = self._episode_key.match(key)
        try:
            if not self._authorized(query.attachment):
                raise unauthorized(ATTACHMENT)
            if m is None or not re.fullmatch(EPISODE_ID_PATTERN, m.group(1)):
                raise ProtocolError(422, "invalid_episode_id",
                                    "ids are 1 to 64 of [A-Za-z0-9_.-]", "id")
            eid = m.group(1)
            secret = payload_of(query.payload).decode(errors="replace") or None  # episode_secret
            store, client = self.runtime.store, self._client(query.attachment)
            data = (store.end(eid, secret, client) if m.group(2)
                    else store.get(eid, secret, client))
        except ProtocolError as e:
            self._reply_err(query, e)
            return
        self._reply(query, key, data)
