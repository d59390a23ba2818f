"""`rig probe`: a dry run of the bring-up against the drives on a bus."""

from __future__ import annotations

import argparse
from typing import Any

from rig.cli.common import heartbeat_ms, joint_nodes, listen_arg, nodes_arg, option, scenario_args, seconds
from rig.controller.options import ControllerOptions
from rig.errors import BusError


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from rig import shell
    from rig.drive.probe import SDO_TIMEOUT

    p = sub.add_parser(
        "probe", help="read the drives over SDO (nothing written, never enabled): could the rig run?"
    )
    scenario_args(p)
    shell.add_can_args(p)
    nodes_arg(p)
    p.add_argument(
        "--timeout",
        type=seconds,
        default=SDO_TIMEOUT,
        metavar="S",
        help=f"wait this long for each SDO answer (default {SDO_TIMEOUT:g})",
    )
    what = "the heartbeat watchdog the controller would write to 0x1016 (as rig controller)"
    option(p, "--consumer-heartbeat-ms", ControllerOptions, what, type=heartbeat_ms, metavar="MS")
    listen_arg(p, "for another CANopen master first (probing beside a running rig would stop it)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """A dry run of the bring-up: SDO reads only, nothing written, the power stage never enabled."""
    import can

    from rig import shell
    from rig.config import load
    from rig.drive.master import Master
    from rig.drive.probe import Expectation, format_report, probe
    from rig.scenario import bus_kind, bus_lines, period_refusal

    scenario = load(args.scenario, args.overrides)
    nodes = joint_nodes(args.nodes, scenario)
    expect = [
        Expectation(
            joint=joint,
            period=scenario.sim.period,
            consumer_heartbeat_ms=args.consumer_heartbeat_ms,
            gear_field=f"joints[{j}].gear_ratio",
        )
        for j, joint in enumerate(scenario.joint_settings())
    ]
    kind = bus_kind(scenario)
    layout = scenario.bus_layout(nodes)
    opened = shell.open_can(args, layout, scenario.joint_names, kind.fd)
    reports = []
    try:
        for b, (name, (spec, bus)) in enumerate(opened.items()):
            on = layout.nodes_on(b)
            heard = listen_for_master(bus, on, args.listen_first)
            if heard:  # its SDO requests would stop a running rig (rig.drive.buswatch)
                where = f"bus {name} ({spec})" if layout.describe(b) else spec
                raise BusError(
                    f"another CANopen master is active on {where}: {' and '.join(heard)}; "
                    "probe the drives when it has stopped"
                )
            try:
                report = probe(
                    Master(bus, frames=kind.frame_format),
                    on,
                    [expect[j] for j in layout.joints_on(b)],
                    timeout=args.timeout,
                )
            except can.CanError as exc:
                raise BusError(f"--can {spec}: {exc}") from None
            reports.append((b, spec, report))
    finally:
        for _, bus in opened.values():
            bus.shutdown()
    rate = f"{1 / scenario.sim.period:g} Hz (sim.period {scenario.sim.period * 1000:g} ms)"
    for b, spec, report in reports:
        where = f"bus {layout.names[b]}: " if layout.describe(b) else ""
        ids = ", ".join(map(str, layout.nodes_on(b)))
        print(f"rig probe: {where}nodes {ids} on {spec}, scenario {scenario.name!r} at {rate}\n")
        print(format_report(report))
    # what the drives' frames would take of the real bus, and whether realtime would refuse it
    said, refused = bus_lines(scenario, nodes=nodes)
    if (line := period_refusal(scenario, None, args.consumer_heartbeat_ms)) is not None:
        refused.insert(0, line)
    print(
        "\n".join(["", *said, *(f"rig probe: a realtime run would be refused: {line}" for line in refused)])
    )
    ok = all(report.ok for _, _, report in reports)
    return 0 if ok and not refused else 1


def listen_for_master(bus: Any, nodes: tuple[int, ...], seconds: float) -> list[str]:
    """What another active master sends, heard on the bus for this long (rig.drive.buswatch)."""
    from rig.drive.buswatch import ForeignMaster
    from rig.drive.master import heard as frames_heard

    heard = ForeignMaster(nodes)
    for f in frames_heard(bus, seconds):
        heard.frame(f)
    return heard.heard()
