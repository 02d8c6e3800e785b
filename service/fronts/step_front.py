"""The one way in for a step, whatever carried it: the screen, the admission with a reserved
place, the decode, the submit to the engine, and the wording of every refusal.

The HTTP face (service/fronts/step_route.py, with the uvicorn fast path) and the zenoh face
(service/fronts/zenoh_endpoint.py) read their transport into the same few inputs (the
credential, the body, its media type, the episode a proxy routed it by, when it arrived) and
send back what `StepFront` returns, so a step is screened here, in one order, for both:

1. `screen`, cheap, in the turn or callback that read the step: the token (`authorize`), the
   body's size (`oversized`), the face's own verdict on ownership (`moved`), and admission's
   precheck on the default deadline (`admit`), which holds the step's place when it passes (a
   step naming a deadline of its own is decided on it, after the parse);
2. `submit`, later (the HTTP loop runs a budget's worth a turn, zenoh its worker thread): the
   decode, the episode header against the body, the engine's admission; a held place is given
   back whatever happens;
3. `finish`: the engine's answer, or its refusal, read from the future.

Everything is returned, never raised: a raised error's traceback holds the frame that holds
the error, a cycle per refusal that only the cyclic collector frees (docs/results/fleet.md).
What a face sends for a refusal is `refused(e)` (counted once; an unexpected error logged and
made the 500), as `refusal_json` and, over HTTP, `retry_after`.
"""

from __future__ import annotations

import logging
from concurrent.futures import Future
from typing import Any

import orjson

from service.engine.admission import OverloadedError
from service.engine.runner import Answer
from service.engine.scheduler import StepEngine
from service.fronts.auth import Tokens, bearer
from service.ops.logs import RateLimitedLog
from service.ops.metrics import Metrics
from service.wire.codec import content_type_of, default_deadline
from service.wire.errors import ProtocolError, too_large
from service.wire.names import EPISODE_HEADER, JSON_TYPE
from service.wire.step_codec import StepCodec

log = logging.getLogger("skeptic.service")

# -- the refusals of a step's way in, worded once ------------------------------------------------


def unauthorized(where: str = "") -> ProtocolError:
    """401; `where` names how a face's clients present the token, if not as a header."""
    return ProtocolError(401, "unauthorized", "a valid bearer token is required"
                         + (f" (as {where})" if where else ""))


def internal() -> ProtocolError:
    return ProtocolError(500, "internal", "internal error; the episode was not changed")


def header_mismatch() -> ProtocolError:
    return ProtocolError(400, "episode_header_mismatch",
                         f"{EPISODE_HEADER} names another episode than the body's episode_id "
                         "(the proxy routed the step by the header)", "episode_id")


def body_timeout(seconds: float) -> ProtocolError:
    return ProtocolError(408, "body_timeout", f"the body did not arrive within {seconds:g} s")


def disconnected() -> ProtocolError:
    return ProtocolError(400, "disconnected", "the client went away mid-body")


def queue_full(waiting: int) -> OverloadedError:
    """A face's own queue is full (zenoh's inbox): refused before the engine is asked."""
    return OverloadedError(f"more than {waiting} requests are waiting", retry_after=1.0)


class NotOwnerError(ProtocolError):
    """503 `not_owner`: a fleet step reached a worker its shard just left; nothing changed."""

    def __init__(self, shard: int | None) -> None:
        super().__init__(503, "not_owner", f"shard {shard} is not served here (it is moving): "
                         "send the step again")


def retry_after(e: ProtocolError) -> int | None:
    """Whole seconds before a refused client should try again (503s only), rounded up."""
    if e.status != 503:
        return None
    return max(1, round(getattr(e, "retry_after", 1.0) + 0.4999))


def refusal_json(e: ProtocolError, **extra: Any) -> bytes:
    """The wire's one error body, plus what a face adds (zenoh: the status and the ids); strings,
    ints and null only, so no finiteness walk (`encode_body`'s) is due: at overload every other
    step gets one."""
    return orjson.dumps({**e.body(), **extra} if extra else e.body())


# -- the way in ----------------------------------------------------------------------------------


class Admitted:
    """A step past its screen: its client, when it arrived (its deadline runs from then), and
    whether it holds a place in admission (`engine.precheck(hold=True)`)."""

    __slots__ = ("arrival", "client", "held")

    def __init__(self, client: str | None, arrival: float, held: bool) -> None:
        self.client = client
        self.arrival = arrival
        self.held = held


class StepFront:
    """Screen, admit, decode and submit one step, and word its refusal, for every face."""

    def __init__(self, engine: StepEngine, decode: StepCodec, metrics: Metrics,
                 tokens: Tokens | None, max_body_bytes: int) -> None:
        self.engine = engine
        self.decode = decode
        self.metrics = metrics
        self.tokens = tokens
        self.max_body_bytes = max_body_bytes
        self.log = RateLimitedLog(log)

    def client_of(self, credential: bytes) -> tuple[bool, str | None]:
        """Whether a presented credential (`Bearer <token>`, or the bare token) may pass, and the
        client it names (None without tokens)."""
        if self.tokens is None:
            return True, None
        name = self.tokens.client(bearer(credential))
        return name is not None, name

    # -- 1. the screen -----------------------------------------------------------------------

    def screen(self, credential: bytes, body: bytes, arrival: float, *,
               moved: ProtocolError | None = None, where: str = "") -> Admitted | ProtocolError:
        """The whole screen of a step whose body is read: the refusal to send at once, or the
        step admitted (its place held, unless it names a deadline of its own)."""
        ok, client = self.client_of(credential)
        if not ok:
            return unauthorized(where)
        refused = self.oversized(len(body)) or moved
        if refused is not None:
            return refused
        return self.admit(client, body, arrival)

    def authorize(self, credential: bytes) -> tuple[str | None, ProtocolError | None]:
        """The screen's first part, for a face that checks the token before reading a body."""
        ok, client = self.client_of(credential)
        return client, None if ok else unauthorized()

    def oversized(self, size: int) -> ProtocolError | None:
        """Past what the bundle's largest valid step needs: refused before it is read, if the
        size is declared (Content-Length), else before it is parsed."""
        return too_large(self.max_body_bytes, size) if size > self.max_body_bytes else None

    def admit(self, client: str | None, body: bytes, arrival: float) -> Admitted | ProtocolError:
        """Admission's verdict on the default deadline before the parse: a step that passes holds
        its place until `submit`; the body is searched for a deadline of its own only when the
        precheck refuses (the search reads the whole body)."""
        refusal = self.engine.precheck(hold=True, count=False)
        if refusal is None:
            return Admitted(client, arrival, True)
        if not default_deadline(body):  # its own deadline decides, after the parse
            return Admitted(client, arrival, False)
        self.metrics.refused("deadline")
        return refusal

    # -- 2. decode and submit ----------------------------------------------------------------

    def submit(self, step: Admitted, body: bytes, content_type: str | None, *,
               reply_type: str | None = None, episode_header: str | None = None,
               sniff: bool = False, moved: ProtocolError | None = None,
               ) -> Future[Answer] | ProtocolError:
        """Decode an admitted step and hand it to the engine: the answer's future, or what refuses
        it. `sniff`: `content_type` is a transport's encoding, told from the body if unnamed
        (zenoh); `reply_type`: the answer's media type (default: the request's); `episode_header`:
        the episode a proxy routed the step by (X-Episode-Id), which must be the body's, else the
        step may have reached a worker that does not own it; `moved`: the face's late verdict on
        ownership (a shard that left while the step waited)."""
        try:
            if moved is not None:
                raise moved
            if sniff:
                content_type = content_type_of(content_type, body)
            req, checked = self.decode(body, content_type)
            if episode_header is not None and episode_header != req.episode_id:
                raise header_mismatch()
        except Exception as e:
            if step.held:  # from engine.submit on, the engine gives the place back itself
                self.engine.release()
            return self._bare(e)
        try:
            return self.engine.submit(req, checked, arrival=step.arrival,
                                      reply_type=reply_type or content_type or JSON_TYPE,
                                      client=step.client, screened=step.held)
        except Exception as e:
            return self._bare(e)

    def _bare(self, e: Exception) -> ProtocolError:
        """A refusal to return, holding no frame: with its traceback or the errors it was raised
        from, it would hold the frames of this call, and through their callers the face's frame
        that holds the refusal (a cycle per refusal). A bug is logged first, then the 500."""
        if not isinstance(e, ProtocolError):
            self.log("internal", "unhandled error on a step", exc_info=e)
            return internal()
        e.__traceback__ = e.__context__ = e.__cause__ = None
        return e

    # -- 3. the answer -------------------------------------------------------------------------

    def finish(self, fut: Future[Answer]) -> Answer | BaseException:
        """The engine's answer, or its refusal: read, not raised (raised here, its traceback would
        hold this frame, which holds the future, which holds the error)."""
        error = fut.exception()
        return fut.result() if error is None else error

    def refused(self, e: BaseException, face: str = "a step") -> ProtocolError:
        """The refusal a face sends for `e`, counted once by its code; anything but a
        ProtocolError is a bug, logged, and the 500 (the episode was not changed)."""
        if not isinstance(e, ProtocolError):
            self.log("internal", "unhandled error on %s", face, exc_info=e)
            e = internal()
        self.metrics.error(e.code)
        return e
