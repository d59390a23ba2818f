"""The runtime under the rig's bus-loop processes, the controller and the emulator, written
once: the Zenoh service opened and closed with the loop (rig.runtime.service), who owns the
process (rig.runtime.ownership), the loop thread's real-time set-up (rig.runtime.realtime)
and the thread itself. Each process keeps only its own domain: what a frame, a cycle and a
command mean to it."""

from __future__ import annotations

import contextlib
import logging
import threading
from collections.abc import Callable, Iterator

import msgspec
import zenoh

from rig import channels as ch
from rig import messages as m
from rig.errors import RigError
from rig.runtime.canary import Canary
from rig.runtime.ownership import Client, Ownership
from rig.runtime.realtime import Realtime
from rig.runtime.service import Service
from rig.zenoh_session import Keys


class ProcessRuntime:
    def __init__(
        self,
        who: str,
        session: zenoh.Session | None,
        keys: Keys,
        telemetry_connect: list[str] | None,
    ) -> None:
        """who: "controller" or "emulator", its channels those under who/ (rig.channels);
        session None: no Zenoh (tests, `--no-zenoh`); telemetry_connect: where the telemetry
        publisher process connects, None to publish from a thread on `session`."""
        self.who = who
        self.keys = keys
        self.log = logging.getLogger(f"rig.{who}")
        self.ownership = Ownership()
        self.realtime: Realtime | None = None
        self.scheduling = "normal"
        self._session = session
        self._telemetry_connect = telemetry_connect
        self._service: Service | None = None

    @property
    def canary(self) -> Canary | None:
        return self.realtime.canary if self.realtime is not None else None

    @property
    def serving(self) -> bool:
        return self._service is not None

    def admit(self, client: Client | None, cmd: object) -> None:
        """OwnedError (a ValueError naming the owner) if `client` may not give `cmd`; a status is open to
        all (rig.runtime.ownership)."""
        self.ownership.admit(client, isinstance(cmd, m.Claim), isinstance(cmd, m.GetStatus))

    def publish(self, channel: ch.Channel, msg: msgspec.Struct) -> None:
        if self._service is not None:
            self._service.put(self.keys.of(channel), msgspec.json.encode(msg), channel.per_cycle)

    def serve(self, answer: Callable[[bytes, Client | None], msgspec.Struct]) -> bool:
        """Answer the commands waiting; True if the owner went since the last call (its own
        liveliness token, or its session's link: rig.runtime.ownership), which releases it."""
        if self._service is None:
            return False
        self._service.serve(answer, lambda: self.ownership.taken)
        if (owner := self.ownership.release_if_gone(*self._service.departures())) is not None:
            self.log.info("released by %s (its liveliness is gone)", owner.who)
            return True
        return False

    def status_due(self, now: float) -> bool:
        """True when the 2 Hz status is due (never without Zenoh)."""
        return self._service is not None and self._service.status_due(now)

    def enter_realtime(self, priority: int, cpu: int, canary: bool = True) -> None:
        """On the loop's thread, after Zenoh has started its own threads."""
        self.realtime = Realtime.enter(priority, cpu=cpu, canary=canary)
        self.scheduling = f"{self.realtime.scheduling}, {self.realtime.memory}"
        self.log.info("%s loop: %s", self.who, self.scheduling)

    @contextlib.contextmanager
    def running(self) -> Iterator[None]:
        """The service open for the loop's lifetime. Commands still waiting at the end get an
        error saying why the process stops; the real-time set-up is undone."""
        if self._session is not None:
            publishes = [self.keys.of(c) for c in ch.CHANNELS if c.suffix.startswith(self.who + "/")]
            self._service = Service(
                self._session,
                self.keys,
                self.who,
                self.keys.cmd(self.who),
                publishes,
                self._telemetry_connect,
            )
        why = f"the {self.who} is stopping"
        try:
            yield
        except RigError as exc:
            why = f"the {self.who} stopped: {exc}"
            raise
        finally:
            if self.realtime is not None:
                self.realtime.close()
            if self._service is not None:
                if dropped := self._service.dropped:
                    self.log.warning("telemetry: %d messages dropped (publisher behind)", dropped)
                self._service.close(why)
                self._service = None


def start_thread(
    run: Callable[[threading.Event], None], name: str
) -> tuple[threading.Thread, threading.Event]:
    """`run(stop)` in a daemon thread (tests, one-process rigs); set the event to stop it."""
    stop = threading.Event()
    th = threading.Thread(target=run, args=(stop,), name=name, daemon=True)
    th.start()
    return th, stop
