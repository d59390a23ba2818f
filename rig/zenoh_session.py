"""Opening Zenoh sessions the rig's way, and its key expressions.

Peers listen and connect on explicit endpoints (loopback by default), with
multicast scouting off: nothing leaves the machine unless configured to.
Gossip scouting stays on, so peers that only know a hub still find each other,
and every peer listens somewhere (an ephemeral loopback port by default):
gossip can only connect peers that have an address to give (measured: with
no listen endpoint, 0 of 20 messages crossed between two peers of one hub).
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass

import zenoh

from rig.channels import Channel

DEFAULT_HUB = "tcp/127.0.0.1:7447"
EPHEMERAL = "tcp/127.0.0.1:0"
#: Publishers block rather than drop when Zenoh's queue is full: they run on an Outbox thread,
#: off the cycle path, and the log must hold every message (with DROP, a loaded 2-core machine
#: lost ~3 % of 32,016 samples between controller and supervisor).
RELIABLE_PUBLISHING = zenoh.CongestionControl.BLOCK


def config(
    listen: list[str] | None = None, connect: list[str] | None = None, mode: str = "peer"
) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "true")
    c.insert_json5("listen/endpoints", json.dumps(listen or [EPHEMERAL]))
    c.insert_json5("connect/endpoints", json.dumps(connect or []))
    return c


def open_session(listen: list[str] | None = None, connect: list[str] | None = None) -> zenoh.Session:
    return zenoh.open(config(listen, connect))


@dataclass(frozen=True)
class Keys:
    """Key expressions under rig/<rig_id>/: the channels (rig.channels), the command queryables
    and the liveliness tokens."""

    rig_id: str = "rig"

    def _k(self, *parts: str) -> str:
        return "/".join(("rig", self.rig_id, *parts))

    def of(self, channel: Channel) -> str:
        return self._k(channel.suffix)

    def cmd(self, process: str) -> str:
        """The command queryable of "controller" or "emulator"."""
        return self._k(process, "cmd")

    @property
    def controller_cmd(self) -> str:
        return self.cmd("controller")

    @property
    def emulator_cmd(self) -> str:
        return self.cmd("emulator")

    def alive(self, process: str) -> str:
        return self._k("alive", process)

    @property
    def alive_all(self) -> str:
        return self._k("alive", "*")


class Outbox:
    """Publishing off the cycle path: a thread that encodes and puts what it is handed
    through a queue, and the Zenoh entities it undeclares on close (the process's own
    thread never waits on Zenoh)."""

    def __init__(
        self,
        name: str,
        publishers: dict[str, zenoh.Publisher],
        declared: list[object],
        prepare: Callable[[str, object], tuple[str, bytes]],
    ) -> None:
        self._queue: queue.SimpleQueue[tuple[str, object] | None] = queue.SimpleQueue()
        self._declared = [*declared, *publishers.values()]

        def run() -> None:
            while (item := self._queue.get()) is not None:
                key, payload = prepare(*item)
                publishers[key].put(payload)

        self._thread = threading.Thread(target=run, name=name, daemon=True)
        self._thread.start()

    def put(self, key: str, obj: object) -> None:
        self._queue.put((key, obj))

    def close(self, timeout: float = 5.0) -> None:
        self._queue.put(None)
        self._thread.join(timeout)
        for d in reversed(self._declared):
            try:
                d.undeclare()  # type: ignore[attr-defined]  # Queryable, Subscriber, Publisher, Token
            except Exception as exc:  # noqa: BLE001 - closing: report, go on
                logging.getLogger("rig").warning("undeclare failed: %s", exc)
        self._declared = []
