"""The Zenoh side of a realtime process, written once for the controller and the emulator:
its command queryable (polled between cycles, never answered on Zenoh's threads), its
liveliness token, its publications (through rig.runtime.telemetry's publisher process, or
a thread when the process was handed a session of its own, as in one-process tests) and
the 2 Hz status timer."""

from __future__ import annotations

from collections.abc import Callable

import msgspec
import zenoh

from rig.runtime.ownership import Client, Provenance, client_from
from rig.runtime.telemetry import Telemetry
from rig.zenoh_session import RELIABLE_PUBLISHING, Keys, Outbox

STATUS_EVERY = 0.5  # s


def _as_is(key: str, payload: object) -> tuple[str, bytes]:
    assert isinstance(payload, bytes)
    return key, payload


class Service:
    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        who: str,
        cmd_key: str,
        publishes: list[str],
        telemetry_connect: list[str] | None,
    ) -> None:
        """telemetry_connect: where the publisher process connects (the process's own Zenoh
        endpoints); None: publish from a thread of this process on `session`."""
        self.queries = session.declare_queryable(cmd_key, zenoh.handlers.FifoChannel(64))
        self._token = session.liveliness().declare_token(keys.alive(who))
        # each supervisor's token is a key of its own run (rig.runtime.ownership): a token on
        # another key, however named, keeps no owner alive
        self._supervisor = session.liveliness().declare_subscriber(
            keys.alive("supervisor") + "/**", zenoh.handlers.FifoChannel(256)
        )
        # a supervisor killed outright also closes its session's link: the owner is gone even
        # where another peer holds a token on the same key
        self._links = session.info.declare_transport_events_listener(zenoh.handlers.FifoChannel(256))
        self._sink: Telemetry | Outbox
        if telemetry_connect is not None:
            self._sink = Telemetry(publishes, telemetry_connect)
            self.publisher = self._sink.zid
            self._declared: list[object] = [self._token, self._supervisor, self._links]
        else:
            pubs = {
                k: session.declare_publisher(k, congestion_control=RELIABLE_PUBLISHING) for k in publishes
            }
            declared = [self._token, self._supervisor, self._links]
            self._sink = Outbox(f"{who}-publisher", pubs, declared, _as_is)
            self._declared = []
            self.publisher = str(session.zid())

        self._next_status = 0.0

    def put(self, key: str, payload: bytes, batch: bool = False) -> None:
        """batch: a per-cycle stream's message, which the telemetry pipe may hold a little."""
        self._sink.put(key, payload, batch)

    @property
    def dropped(self) -> int:
        return self._sink.dropped if isinstance(self._sink, Telemetry) else 0

    def serve(
        self, answer: Callable[[bytes, Client | None], msgspec.Struct], taken: Callable[[], int]
    ) -> None:
        """Answer every command waiting, in order, with who sent it (rig.runtime.ownership). Every
        reply carries the process's Provenance: where its telemetry comes from (the Zenoh id its
        puts carry as their source) and `taken()`, the commands taken from its owner."""
        while (q := self.queries.try_recv()) is not None:
            payload = q.payload.to_bytes() if q.payload is not None else b""
            client = client_from(q.attachment.to_bytes() if q.attachment is not None else None)
            reply = msgspec.json.encode(answer(payload, client))
            provenance = msgspec.json.encode(Provenance(publisher=self.publisher, taken=taken()))
            q.reply(q.key_expr, reply, attachment=provenance)
            q.drop()

    def departures(self) -> tuple[set[str], set[str]]:
        """Since the last call: the keys of supervisor tokens that went, and the Zenoh ids of
        sessions whose link closed."""
        tokens, sessions = set(), set()
        while (s := self._supervisor.try_recv()) is not None:
            if s.kind == zenoh.SampleKind.DELETE:
                tokens.add(str(s.key_expr))
        while (e := self._links.try_recv()) is not None:
            if e.kind == zenoh.SampleKind.DELETE:
                sessions.add(str(e.transport.zid))
        return tokens, sessions

    def status_due(self, now: float) -> bool:
        """True every STATUS_EVERY seconds of `now` (monotonic s)."""
        if now < self._next_status:
            return False
        self._next_status = now + STATUS_EVERY
        return True

    def _refuse_waiting(self, why: str, handler: zenoh.handlers.Handler[zenoh.Query]) -> None:
        try:
            while (q := handler.try_recv()) is not None:
                q.reply_err(why)
                q.drop()
        except zenoh.ZError:  # undeclared: "channel is empty and closed" once the rest is read
            pass

    def close(self, why: str = "stopping") -> None:
        """Commands still waiting get an error saying why (else their senders wait out their
        timeout, and Zenoh holds the session open for them), then everything is undeclared."""
        handler = self.queries.handler  # still readable once the queryable is undeclared
        self._refuse_waiting(why, handler)
        self.queries.undeclare()
        self._refuse_waiting(why, handler)  # any that arrived meanwhile
        self._sink.close()
        for d in self._declared:
            d.undeclare()  # type: ignore[attr-defined]
