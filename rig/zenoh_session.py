"""Opening Zenoh sessions the rig's way, and its key expressions.

Peers listen and connect on explicit endpoints (loopback by default), with
multicast scouting off: nothing leaves the machine unless configured to.
Gossip scouting stays on, so peers that only know a hub still find each other,
and every peer listens somewhere (an ephemeral loopback port by default):
gossip can only connect peers that have an address to give (measured: with
no listen endpoint, 0 of 20 messages crossed between two peers of one hub).

A Zenoh configuration file (`--zenoh-config`, json5) can add what Zenoh itself offers for
use across machines: TLS endpoints, user-password authentication, access control
(docs/security.md). The file is the base; the rig sets mode and scouting over it, and the
endpoints the command line gives.
"""

from __future__ import annotations

import json
import logging
import queue
import re
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zenoh

from rig.channels import Channel
from rig.errors import RigError, ScenarioError

DEFAULT_HUB = "tcp/127.0.0.1:7447"
EPHEMERAL = "tcp/127.0.0.1:0"
#: Publishers block rather than drop when Zenoh's queue is full: they run on an Outbox thread,
#: off the cycle path, and the log must hold every message (with DROP, a loaded 2-core machine
#: lost ~3 % of 32,016 samples between controller and supervisor).
RELIABLE_PUBLISHING = zenoh.CongestionControl.BLOCK
#: how a rig process with --zenoh-config tells its telemetry publisher process
#: (rig.runtime.telemetry) to join as it did, as JSON {"config_file": ..., "listen": [...]}:
#: without the file's credentials the publisher is refused, and the supervisor must be able to
#: reach it where its parent listens (rig.shell.process sets it)
TELEMETRY_ENV = "RIG_ZENOH_TELEMETRY"


def _one_line(exc: Exception) -> str:
    """Zenoh's error text in one line, without the Rust source location it ends with."""
    text = " ".join(str(exc).split())
    return re.sub(r"\s+at \S+\.rs:\d+\.?$", "", text)


def any_port(endpoint: str) -> str:
    """The endpoint on a port the system picks: tcp/0.0.0.0:7448 -> tcp/0.0.0.0:0."""
    return re.sub(r":\d+(?=$|[?#])", ":0", endpoint, count=1)


def load_config(path: str | Path) -> zenoh.Config:
    """A Zenoh configuration file as Zenoh reads it (raises ScenarioError, in one line)."""
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:
        raise ScenarioError(f"--zenoh-config {path}: {_one_line(exc)}") from None


def _peer_list(value: object) -> list[str]:
    # Zenoh's endpoint lists may be per mode ({"peer": [...], "router": [...]}); the rig runs peers
    if isinstance(value, dict):
        value = value.get("peer", [])
    return [str(e) for e in value] if isinstance(value, list) else []


def endpoints(c: zenoh.Config) -> tuple[list[str], list[str]]:
    """(listen, connect) endpoints a peer with this configuration uses."""
    return (
        _peer_list(json.loads(c.get_json("listen/endpoints"))),
        _peer_list(json.loads(c.get_json("connect/endpoints"))),
    )


def file_endpoints(c: zenoh.Config) -> tuple[list[str], list[str]]:
    """The endpoints a loaded file names itself: ([], []) where it leaves Zenoh's defaults."""
    default = zenoh.Config()

    def named(key: str) -> list[str]:
        given = c.get_json(key)
        return [] if given == default.get_json(key) else _peer_list(json.loads(given))

    return named("listen/endpoints"), named("connect/endpoints")


def config(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str = "peer",
    config_file: str | Path | None = None,
    zid: str | None = None,
) -> zenoh.Config:
    """The rig's Zenoh configuration, over `config_file` if given. Mode and scouting are the
    rig's always; the endpoints given here replace the file's, and where none are given the
    file's are kept (a file for TLS names tls/ endpoints). zid: the session's Zenoh id (else
    Zenoh picks one)."""
    c = load_config(config_file) if config_file is not None else zenoh.Config()
    if zid is not None:
        c.insert_json5("id", json.dumps(zid))
    in_file = file_endpoints(c) if config_file is not None else ([], [])
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "true")
    if listen or not in_file[0]:
        c.insert_json5("listen/endpoints", json.dumps(listen or [EPHEMERAL]))
    if connect or not in_file[1]:
        c.insert_json5("connect/endpoints", json.dumps(connect or []))
    return c


def open_session(
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    config_file: str | Path | None = None,
    zid: str | None = None,
) -> zenoh.Session:
    c = config(listen, connect, config_file=config_file, zid=zid)
    if config_file is None:
        return zenoh.open(c)
    try:  # what only opening checks (a missing password file, a bad ACL) is the file's fault
        return zenoh.open(c)
    except zenoh.ZError as exc:
        raise RigError(f"Zenoh would not open with --zenoh-config {config_file}: {_one_line(exc)}") from None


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


class SourcedPublisher:
    """A publisher whose every put carries Zenoh's source information: its own entity id (its
    session's Zenoh id) and a sequence number that counts its puts from 0. Zenoh leaves both to the
    sender, so they prove nothing against a deliberate forger; they let a subscriber tell this
    stream from a stranger's on the same key, and see one that does not run on
    (rig.supervisor.intake)."""

    def __init__(self, publisher: zenoh.Publisher) -> None:
        self.publisher = publisher
        self._id = publisher.id
        self._sn = 0

    def put(self, payload: bytes | zenoh.ZBytes) -> None:
        self.publisher.put(payload, source_info=zenoh.SourceInfo(self._id, self._sn))
        self._sn += 1

    def undeclare(self) -> None:
        self.publisher.undeclare()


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
        sourced = {k: SourcedPublisher(p) for k, p in publishers.items()}

        def run() -> None:
            while (item := self._queue.get()) is not None:
                key, payload = prepare(*item)
                sourced[key].put(payload)

        self._thread = threading.Thread(target=run, name=name, daemon=True)
        self._thread.start()

    def put(self, key: str, obj: object, batch: bool = False) -> None:
        """batch: ignored (a queue to a thread has no system call per message to save)."""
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
