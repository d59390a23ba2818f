"""What every process shares: stop on SIGINT/SIGTERM, logging, transport and Zenoh options."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import socket
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import zenoh

from rig.drive.layout import DEFAULT_BUS, BusLayout, shared_transport, transports
from rig.drive.transport import loopback_spec, socketcan_available
from rig.errors import BusError, ScenarioError
from rig.vocabulary import Clock
from rig.zenoh_session import (
    DEFAULT_HUB,
    TELEMETRY_ENV,
    any_port,
    config,
    endpoints,
    file_endpoints,
    load_config,
)

if TYPE_CHECKING:
    from rig.config import Scenario


def stop_on_signals() -> threading.Event:
    """An event set by the first SIGINT, SIGTERM or SIGHUP (a second one interrupts as usual)."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        logging.getLogger("rig").info("%s: stopping", signal.Signals(signum).name)
        stop.set()
        signal.signal(signum, signal.default_int_handler if signum == signal.SIGINT else signal.SIG_DFL)

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)
    return stop


def bus(spec: str, fd: bool = False, **kwargs: Any) -> Any:
    """The bus a --can spec names, for CAN FD frames where fd (raises BusError saying why it
    cannot be opened)."""
    import can

    from rig.drive.transport import open_bus

    try:
        return open_bus(spec, fd=fd, **kwargs)
    except (can.CanError, OSError, ValueError, OverflowError) as exc:
        hint = ""
        if spec.startswith("socketcan") and not socketcan_available(spec.partition(":")[2] or "vcan0"):
            hint = " (this kernel has no such CAN interface; --can loopback needs none)"
        raise BusError(f"--can {spec}: {exc}{hint}") from None


def check_can(specs: dict[str, str], fd: bool = False) -> None:
    """Open and close each bus once: a bad spec, or FD asked of a transport without it, fails
    before anything starts."""
    for spec in specs.values():
        bus(spec, fd).shutdown()


def shown(specs: dict[str, str]) -> str:
    """The transports for a message: the one spec of one default bus, else BUS=SPEC each."""
    if list(specs) == [DEFAULT_BUS]:
        return specs[DEFAULT_BUS]
    return ", ".join(f"{b}={spec}" for b, spec in specs.items())


def default_can() -> str:
    return "socketcan:vcan0" if socketcan_available("vcan0") else "loopback"


def can_spec(given: str | None, rig_id: str, bus: str = DEFAULT_BUS) -> str:
    """One bus's transport: as given (plain `loopback` takes a port of the rig id's own, and of
    the bus's for any but the default bus), else socketcan:vcan0 if the kernel has it, else
    that loopback bus."""
    spec = given or default_can()
    if spec != "loopback":
        return spec
    return loopback_spec(rig_id if bus == DEFAULT_BUS else f"{rig_id}/{bus}")


def can_specs(
    given: list[str] | None, layout: BusLayout, rig_id: str, joint_names: tuple[str, ...] = ()
) -> dict[str, str]:
    """Each bus's transport, in the layout's order, from --can as given (BUS=SPEC each, or one
    SPEC for one bus); none given: one bus as can_spec says, several each a loopback bus of its
    own (a port from the rig id and the bus's name). ScenarioError, in one line, for a joint on
    a bus not given, a transport for a bus no joint is on, or two buses on one transport."""
    try:
        chosen = transports(given or [], layout, joint_names)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    if not given and layout.count > 1:
        chosen = {b: "loopback" for b in layout.names}
    specs = {b: can_spec(chosen.get(b), rig_id, b) for b in layout.names}
    if not given:  # two default ports that fall together (1 in 1000): the next one, for the later bus
        taken: set[str] = set()
        for b, spec in specs.items():
            k = 1
            while spec in taken and spec.startswith("loopback"):
                spec = loopback_spec(f"{rig_id}/{b}/{k}")
                k += 1
            specs[b] = spec
            taken.add(spec)
    if (line := shared_transport(specs)) is not None:
        raise ScenarioError(line)
    return specs


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def add_can_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--can",
        action="append",
        default=None,
        metavar="[BUS=]SPEC",
        help="CAN transport: socketcan:IFACE, loopback[:GROUP:PORT], virtual[:NAME] or "
        "python-can:INTERFACE[:CHANNEL]; BUS=SPEC for each bus the joints name (repeatable; a bare "
        "SPEC for a scenario of one bus). Default: one bus on socketcan:vcan0 if it exists, else "
        "loopback; several buses a loopback bus each. Plain loopback takes a port of the "
        "--rig-id's (and the bus's) own",
    )
    p.add_argument(
        "--busy-poll",
        type=float,
        default=None,
        metavar="US",
        help="loopback only: poll the socket for up to US microseconds before sleeping "
        "(lower latency, more CPU; default 1000 in lockstep, 0 in realtime)",
    )


def open_can(
    args: argparse.Namespace, layout: BusLayout, joint_names: tuple[str, ...] = (), fd: bool = False
) -> dict[str, tuple[str, Any]]:
    """Each bus's (spec, bus), in the layout's order, from --can and --busy-poll; fd: for the
    CAN FD frames of an FD scenario (every bus: they share its [bus]). Those opened are shut
    again if a later one fails."""
    specs = can_specs(args.can, layout, getattr(args, "rig_id", "rig"), joint_names)
    busy = args.busy_poll
    if busy is None:  # lockstep waits on the peer every cycle: polling wins ~2.5x in cycles/s
        busy = 1000.0 if getattr(args, "clock", Clock.LOCKSTEP) == Clock.LOCKSTEP else 0.0
    opened: dict[str, tuple[str, Any]] = {}
    try:
        for b, spec in specs.items():
            extra = {"busy_poll": busy * 1e-6} if spec.startswith("loopback") and busy else {}
            opened[b] = spec, bus(spec, fd, **extra)
    except BusError:
        for _, opened_bus in opened.values():
            opened_bus.shutdown()
        raise
    return opened


def add_zenoh_args(p: argparse.ArgumentParser, listen_default: bool = False) -> None:
    p.add_argument("--rig-id", default="rig", help="key-expression prefix rig/<id>/ (default: rig)")
    default = f" (default: {DEFAULT_HUB})" if listen_default else ""
    p.add_argument(
        "--zenoh-listen",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to listen on (repeatable){default}",
    )
    p.add_argument(
        "--zenoh-connect",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to connect to (repeatable; default: {DEFAULT_HUB} unless listening there)",
    )
    p.add_argument("--no-zenoh", action="store_true", help="run without Zenoh (no commands, no telemetry)")
    add_zenoh_config_arg(p)


def add_zenoh_config_arg(p: argparse.ArgumentParser, note: str = "") -> None:
    p.add_argument(
        "--zenoh-config",
        type=Path,
        default=None,
        metavar="FILE",
        help="a Zenoh configuration file (json5) under the rig's settings: authentication, access "
        f"control, TLS endpoints (docs/security.md){note}",
    )


def zenoh_endpoints(args: argparse.Namespace, listen_default: bool = False) -> tuple[list[str], list[str]]:
    """(listen, connect) from the command line, the rig's defaults where it gives none. A
    --zenoh-config file that names endpoints replaces those defaults: an empty list then keeps
    the file's (raises ScenarioError, in one line, if the file cannot be used)."""
    if args.zenoh_config is not None and any(file_endpoints(load_config(args.zenoh_config))):
        return args.zenoh_listen or [], args.zenoh_connect or []
    listen = args.zenoh_listen if args.zenoh_listen is not None else ([DEFAULT_HUB] if listen_default else [])
    connect = (
        args.zenoh_connect
        if args.zenoh_connect is not None
        else ([] if DEFAULT_HUB in listen else [DEFAULT_HUB])
    )
    return listen, connect


def setup_logging(verbose: bool) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )


@dataclass
class Process:
    """What a rig process runs on: its scenario, stop event, CAN bus and Zenoh session."""

    scenario: Scenario
    stop: threading.Event
    #: each bus's transport and the bus, in the order of the joints' buses
    specs: dict[str, str]
    buses: dict[str, Any]
    session: zenoh.Session | None
    #: where the telemetry publisher process connects: the hub this process knows
    telemetry_connect: list[str] | None = None


@contextlib.contextmanager
def process(args: argparse.Namespace) -> Iterator[Process]:
    """Logging, scenario, signal handling, CAN and Zenoh for `rig emulator` and `rig controller`,
    closed in order however the process ends; a bus for each of the drives' buses."""
    from rig.cli.common import joint_nodes
    from rig.config import load
    from rig.scenario import bus_kind
    from rig.zenoh_session import open_session

    setup_logging(args.verbose)
    scenario = load(args.scenario, args.overrides)
    if not args.no_zenoh:
        listen, connect = zenoh_endpoints(args)  # a bad --zenoh-config fails before the bus opens
    layout = scenario.bus_layout(joint_nodes(args.nodes, scenario))
    stop = stop_on_signals()
    opened = open_can(args, layout, scenario.joint_names, bus_kind(scenario).fd)
    session = None
    try:
        telemetry = None
        if not args.no_zenoh:
            listening, connecting = endpoints(config(listen, connect, config_file=args.zenoh_config))
            if args.zenoh_config is not None:
                # inherited by the telemetry publisher process (set before Zenoh's threads start)
                hand = {"config_file": str(args.zenoh_config), "listen": [any_port(e) for e in listening]}
                os.environ[TELEMETRY_ENV] = json.dumps(hand)
            # before any real-time scheduling, so Zenoh's threads stay normal
            session = open_session(listen, connect, config_file=args.zenoh_config)
            telemetry = connecting + [e for e in listening if not e.endswith(":0")]
        specs = {b: spec for b, (spec, _) in opened.items()}
        yield Process(scenario, stop, specs, {b: bus for b, (_, bus) in opened.items()}, session, telemetry)
    finally:
        if session is not None:
            session.close()
        for _, opened_bus in opened.values():
            opened_bus.shutdown()
