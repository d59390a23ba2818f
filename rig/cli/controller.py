"""`rig controller`: the CANopen master, the SYNC producer at the scenario's cycle rate."""

from __future__ import annotations

import argparse
import sys
from typing import TYPE_CHECKING

from rig.cli.common import (
    buses_fit,
    cpu_arg,
    joint_nodes,
    listen_arg,
    max_late_arg,
    max_torque_arg,
    node_id,
    option,
    process_parser,
    spin_arg,
    watchdog_arg,
)
from rig.controller.options import ControllerOptions
from rig.errors import ScenarioError

if TYPE_CHECKING:
    from rig.config import Scenario


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    d = ControllerOptions()
    about = "the CANopen master running the learning law, at the scenario's cycle rate (the paper: 1 kHz)"
    p = process_parser(sub, "controller", about, d)
    option(p, "--heartbeat-ms", d, "master heartbeat period", metavar="MS")
    watchdog = "drives fault if the master's heartbeat is missing this long (0x1016)"
    option(p, "--consumer-heartbeat-ms", d, watchdog, metavar="MS")
    option(p, "--max-missing", d, "stop after this many cycles without TPDOs", metavar="N")
    option(p, "--tpdo-timeout", d, "lockstep: seconds to wait for a cycle's TPDOs", metavar="S")
    p.add_argument("--reset-faults", action="store_true", help="clear drive faults at bring-up")
    max_torque_arg(p)
    p.add_argument(
        "--expect-node",
        type=node_id,
        action="append",
        default=[],
        metavar="N",
        help="another node whose heartbeat may be on the bus, such as an I/O module (repeatable; "
        "any other heartbeat stops the drives)",
    )
    listen_arg(p, "for another CANopen master before it takes the bus")
    from rig.controller.core import HoldGains

    hold = HoldGains()
    p.add_argument(
        "--settle",
        type=float,
        nargs=2,
        default=None,
        metavar=("RAD", "RAD_PER_S"),
        help=f"a move has settled when every joint is this near its target and this slow for "
        f"{hold.settle_time * 1000:g} ms (default {hold.settle_position:g} {hold.settle_velocity:g}); "
        "loosen it for noisy encoders",
    )
    option(p, "--wait-for-drives", d, "wait this long for the drives to answer at start-up, s", metavar="S")
    p.add_argument(
        "--ignore-supervisor",
        action="store_true",
        help="keep driving if the supervisor disappears (default: quick stop)",
    )
    p.add_argument("--no-samples", action="store_true", help="do not publish per-cycle samples")
    option(p, "--rt-priority", d, "SCHED_FIFO priority in realtime", metavar="P")
    spin_arg(p)
    max_late_arg(p)
    cpu_arg(p)
    p.add_argument(
        "--no-canary",
        action="store_true",
        help="realtime: no canary beside the loop (late cycles then cannot be told from machine stalls)",
    )
    watchdog_arg(p)
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig import shell
    from rig.arm.model import arm_model
    from rig.config import load
    from rig.controller.core import HoldGains, Supervision
    from rig.controller.limits import CommandLimits
    from rig.controller.process import ControllerProcess
    from rig.drive.master import DriveError
    from rig.scenario import bus_kind
    from rig.zenoh_session import Keys

    # checked here, before any bus or session is opened
    scenario = load(args.scenario, args.overrides)
    arm = arm_model(scenario)
    settle = {}
    if args.settle is not None:
        settle = {"settle_position": args.settle[0], "settle_velocity": args.settle[1]}
    try:
        hold = HoldGains.for_scenario(scenario, **settle)
    except ValueError as exc:
        raise ScenarioError(f"--settle: {exc}") from None
    options = controller_options(args, scenario)
    said = buses_fit(scenario, args.clock, options.heartbeat_ms, options.nodes, options.consumer_heartbeat_ms)
    with shell.process(args) as p:
        proc = ControllerProcess(
            p.buses,
            options,
            kinematics=arm.kinematics,
            posture=arm.posture(arm.seed()),
            joint_names=scenario.joint_names,
            period=scenario.sim.period,
            session=p.session,
            keys=Keys(args.rig_id),
            hold=hold,
            supervision=Supervision.for_scenario(scenario, max_missing=options.max_missing),
            limits=CommandLimits.for_scenario(scenario),
            telemetry_connect=p.telemetry_connect,
            joints=scenario.joint_settings(),
            frame_format=bus_kind(scenario).frame_format,
        )
        nodes = ", ".join(f"{name} {n}" for name, n in zip(scenario.joint_names, options.nodes, strict=True))
        print(
            f"rig controller: {arm.description.name}, nodes {nodes} on {shell.shown(p.specs)}, {args.clock}",
            flush=True,
        )
        print("\n".join(said), flush=True)
        try:
            proc.run(p.stop)
        except DriveError as exc:
            print(f"rig controller: error: {exc}", file=sys.stderr, flush=True)
            return 1
        print(f"rig controller: stopped after {proc.cycles} cycles, {len(proc.summaries)} trials", flush=True)
    return 0


def controller_options(args: argparse.Namespace, scenario: Scenario) -> ControllerOptions:
    """`rig controller`'s options from its command line (ScenarioError names what is wrong)."""
    try:
        nodes = joint_nodes(args.nodes, scenario)
        return ControllerOptions(
            nodes=nodes,
            buses=scenario.bus_layout(nodes).joint_buses(),
            clock=args.clock,
            heartbeat_ms=args.heartbeat_ms,
            consumer_heartbeat_ms=args.consumer_heartbeat_ms,
            max_missing=args.max_missing,
            tpdo_timeout=args.tpdo_timeout,
            wait_for_drives=args.wait_for_drives,
            reset_faults=args.reset_faults,
            require_supervisor=not args.ignore_supervisor,
            publish_samples=not args.no_samples,
            rt_priority=args.rt_priority,
            spin_us=args.spin_us,
            max_late=args.max_late,
            canary=not args.no_canary,
            cpu=args.cpu,
            expected_nodes=tuple(args.expect_node),
            listen_first=args.listen_first,
            max_torque_percent=args.max_torque,
        ).stretched(args.watchdog_scale)
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
