"""Fleet membership over zenoh liveliness, and the claim protocol that moves shards safely.

Every worker of fleet F holds, for as long as its zenoh session lives, the liveliness tokens

    skeptic/fleet/<F>/member/<worker>        "I am live and ready" (declared after warm-up)
    skeptic/fleet/<F>/claim/<k>/<worker>     "I own shard k, or am about to"

and subscribes to both (with history, so a joining worker learns the present at once). A worker
killed by SIGKILL loses its session's TCP link, and the router deletes its tokens at once (a
machine lost without a FIN: after the zenoh lease, `transport/link/tx/lease`).

Why claims as well as members: a shard must never be served by two workers at once, or one
robot's consecutive steps could alternate between two episode states. Rendezvous hashing over
the members (`service.fronts.shards`) says who should own a shard, but two workers' views of the
members can differ for a moment. So a worker serves shard k only after it claimed k while nobody
else did and `settle` seconds passed without an out-weighing rival claim; and a worker that
stops owning k first stops taking k's steps, answers the ones it admitted, forgets their
episodes, and only then drops its claim. The next owner therefore starts strictly after the
last answer of the previous one, from no state (`restarted`, radius q_max), and a worker that
regains a shard later does not resume a stale state.

`ShardController.tick` runs on the zenoh endpoint's worker thread (every zenoh call of the
endpoint happens there); the liveliness callbacks only record what they saw and wake it.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

from service.fronts.shards import moves
from service.wire.names import NUM_SHARDS, fleet_prefix

log = logging.getLogger("skeptic.fleet")


@dataclass(frozen=True)
class FleetSettings:
    name: str
    """The fleet (one key chunk): skeptic/fleet/<name>/..."""
    settle: float
    """Seconds a fresh claim must stand unchallenged before its shard is served (longer than
    liveliness news takes to reach every worker through the routers; the operator's setting:
    `ZenohSettings.fleet_settle`)."""
    shards: int = NUM_SHARDS
    tick: float = 0.05
    """Seconds between two looks at the membership (news wakes the controller earlier)."""


class Membership:
    """This worker's tokens, and what it sees of the others' (from zenoh's callback threads)."""

    def __init__(self, session: zenoh.Session, settings: FleetSettings, me: str,
                 on_news: Callable[[], None]) -> None:
        self.session = session
        self.settings = settings
        self.me = me
        self.on_news = on_news
        root = fleet_prefix(settings.name)
        self._member_key = f"{root}/member"
        self._claim_key = f"{root}/claim"
        self._lock = threading.Lock()
        self._members: set[str] = set()
        self._claims: dict[int, set[str]] = {}
        self._tokens: dict[int, Any] = {}
        self._member_token: Any = None
        self._subscribers: list[Any] = []
        self._gone: set[str] = set()
        """Tokens the subscribers saw deleted: an older snapshot must not bring them back."""
        self._tok_lock = threading.Lock()
        """Tokens are declared on the endpoint's thread and withdrawn on the watchdog's."""
        self.withdrawn = False

    def start(self, timeout: float = 2.0) -> Membership:
        """Subscribe, then ask for the present tokens and wait for the answer: a worker that
        claimed before it heard of the others' claims would claim every shard at once (the
        subscribers' history arrives on their own, later, threads)."""
        lv = self.session.liveliness()
        self._subscribers = [
            lv.declare_subscriber(f"{self._member_key}/*", self._on_member, history=True),
            lv.declare_subscriber(f"{self._claim_key}/*/*", self._on_claim, history=True),
        ]
        for key, record in ((f"{self._member_key}/*", self._on_member),
                            (f"{self._claim_key}/*/*", self._on_claim)):
            for reply in lv.get(key, timeout=timeout):
                if reply.ok is not None:
                    record(reply.ok, snapshot=True)
        return self

    def join(self) -> None:
        """Announce this worker (once it can answer)."""
        with self._tok_lock:
            if self.withdrawn:
                return
            if self._member_token is None:
                self._member_token = self.session.liveliness().declare_token(
                    f"{self._member_key}/{self.me}")
        with self._lock:
            self._members.add(self.me)

    def withdraw(self) -> None:
        """Drop the member and every claim token at once, from any thread (service.ops.watchdog):
        the others see this worker gone and take its shards; nothing is declared again until
        `rejoin`."""
        with self._tok_lock:
            self.withdrawn = True
            tokens = [*self._tokens.values(), self._member_token]
            self._tokens.clear()
            self._member_token = None
        for token in tokens:
            if token is not None:
                with contextlib.suppress(Exception):
                    token.undeclare()
        with self._lock:
            self._members.discard(self.me)
            for ws in self._claims.values():
                ws.discard(self.me)

    def rejoin(self) -> None:
        with self._tok_lock:
            self.withdrawn = False
        self.join()

    def claim(self, shard: int) -> None:
        with self._tok_lock:
            if self.withdrawn:
                return
            if shard not in self._tokens:
                self._tokens[shard] = self.session.liveliness().declare_token(
                    f"{self._claim_key}/{shard}/{self.me}")

    def unclaim(self, shard: int) -> None:
        with self._tok_lock:
            token = self._tokens.pop(shard, None)
        if token is not None:
            with contextlib.suppress(Exception):
                token.undeclare()
        with self._lock:
            self._claims.get(shard, set()).discard(self.me)

    def view(self) -> tuple[frozenset[str], dict[int, frozenset[str]]]:
        """The live members and every shard's claimants, as seen now."""
        with self._lock:
            return (frozenset(self._members),
                    {k: frozenset(v) for k, v in self._claims.items() if v})

    def stop(self) -> None:
        for s in self._subscribers:
            with contextlib.suppress(Exception):
                s.undeclare()
        self._subscribers = []
        for shard in list(self._tokens):
            self.unclaim(shard)
        if self._member_token is not None:
            with contextlib.suppress(Exception):
                self._member_token.undeclare()
            self._member_token = None

    # zenoh threads: record and wake, nothing more

    def _present(self, sample: zenoh.Sample, snapshot: bool) -> bool | None:
        """Whether the token is there (None: a snapshot's, of a token deleted since); call
        with the lock held. The subscribers' news is authoritative, the snapshot only fills in
        what their history has not delivered yet."""
        key = str(sample.key_expr)
        if sample.kind == zenoh.SampleKind.DELETE:
            self._gone.add(key)
            return False
        if snapshot:
            return None if key in self._gone else True
        self._gone.discard(key)
        return True

    def _on_member(self, sample: zenoh.Sample, snapshot: bool = False) -> None:
        worker = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            present = self._present(sample, snapshot)
            if present is False:
                self._members.discard(worker)
            elif present:
                self._members.add(worker)
        self.on_news()

    def _on_claim(self, sample: zenoh.Sample, snapshot: bool = False) -> None:
        *_, shard, worker = str(sample.key_expr).split("/")
        if not shard.isdigit():
            return
        with self._lock:
            present = self._present(sample, snapshot)
            ws = self._claims.setdefault(int(shard), set())
            if present is False:
                ws.discard(worker)
            elif present:
                ws.add(worker)
        self.on_news()


class ShardController:
    """Claims, serves, drains and releases shards as the membership changes.

    `serve(k)` declares shard k's queryables and subscriber; `unserve(k)` undeclares them;
    `in_flight(k)` counts k's steps admitted and not yet answered; `forget(k)` drops the episode
    state of k's robots. All four run on the caller's thread (the endpoint's worker)."""

    def __init__(self, membership: Membership, *, serve: Callable[[int], None],
                 unserve: Callable[[int], None], in_flight: Callable[[int], int],
                 forget: Callable[[int], None], clock: Callable[[], float] = time.monotonic
                 ) -> None:
        self.membership = membership
        self.settings = membership.settings
        self._serve, self._unserve = serve, unserve
        self._in_flight, self._forget = in_flight, forget
        self.clock = clock
        self.claimed: dict[int, float] = {}
        """Shards claimed and not served yet, with when."""
        self.serving: set[int] = set()
        self.draining: set[int] = set()
        self.moves_made = 0
        self.due_at: float | None = None
        """When the earliest claim has stood `settle` (the clock's time; None: no claim): the
        ticker wakes then rather than at its next tick, which would add up to a tick to every
        hand-over. Written by `tick`, read from the ticker's thread (one float)."""

    def tick(self) -> None:
        m = self.membership
        now = self.clock()
        members, claims = m.view()
        held = set(self.claimed) | self.serving
        plan = moves(m.me, members, claims, held, self.settings.shards)
        if plan.release or plan.claim:
            log.debug("fleet %s: members %s; claim %s, release %s", self.settings.name,
                      sorted(members), sorted(plan.claim), sorted(plan.release))
        for k in plan.release:
            if k in self.serving:
                self.serving.discard(k)
                self._unserve(k)
                self.draining.add(k)
            else:
                self.claimed.pop(k, None)
                m.unclaim(k)
        for k in sorted(self.draining):
            if self._in_flight(k) == 0:
                self._forget(k)
                m.unclaim(k)
                self.draining.discard(k)
                self.moves_made += 1
        for k in plan.claim - self.draining:
            m.claim(k)
            self.claimed[k] = now
        for k, since in sorted(self.claimed.items()):
            if now - since >= self.settings.settle:
                del self.claimed[k]
                self.serving.add(k)
                self._serve(k)
                self.moves_made += 1
        self.due_at = (min(self.claimed.values()) + self.settings.settle if self.claimed
                       else None)

    def owns(self, shard: int | None) -> bool:
        return shard is not None and shard in self.serving

    def stop(self) -> None:
        """Stop serving everything (the claims go with the session, after the last answers)."""
        for k in sorted(self.serving):
            self._unserve(k)
        self.serving.clear()
