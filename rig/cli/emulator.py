"""`rig emulator`: the plant emulator process."""

from __future__ import annotations

import argparse

from rig.cli.common import cpu_arg, joint_nodes, listen_arg, option, process_parser
from rig.errors import ScenarioError
from rig.plant_emulator.options import EmulatorOptions
from rig.vocabulary import Timing, words


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    d = EmulatorOptions()
    what = "the plant emulator: the arm's CiA 402 drives and its physics, on CAN"
    p = process_parser(sub, "emulator", what, d)
    p.add_argument(
        "--timing",
        choices=words(Timing),
        default=d.timing,
        help="cia402: torque acts from the next SYNC; ideal: over the current period (lockstep only)",
    )
    option(p, "--truth-every", d, "publish ground truth every N SYNCs", metavar="N")
    option(
        p,
        "--rt-priority",
        d,
        "realtime: SCHED_FIFO priority of the bus thread (0: normal scheduling)",
        metavar="P",
    )
    cpu_arg(p)
    listen_arg(p, "for drives with its node ids before it boots its own")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig import shell
    from rig.config import load
    from rig.plant_emulator.process import EmulatorProcess
    from rig.zenoh_session import Keys

    scenario = load(args.scenario, args.overrides)
    try:
        options = EmulatorOptions(
            nodes=joint_nodes(args.nodes, scenario),
            clock=args.clock,
            timing=args.timing,
            truth_every=args.truth_every,
            rt_priority=args.rt_priority,
            cpu=args.cpu,
            listen_first=args.listen_first,
        )
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    with shell.process(args) as p:
        proc = EmulatorProcess(
            p.scenario,
            p.buses,
            options,
            session=p.session,
            keys=Keys(args.rig_id),
            telemetry_connect=p.telemetry_connect,
        )
        nodes = ", ".join(map(str, proc.core.config.node_ids))
        print(
            f"rig emulator: nodes {nodes} on {shell.shown(p.specs)}, {args.clock}, "
            f"{args.timing} timing, scenario {p.scenario.name!r}"
            + ("" if p.session is None else f", Zenoh rig/{args.rig_id}/emulator"),
            flush=True,
        )
        proc.run(p.stop)
        print(
            f"rig emulator: stopped; {proc.frames_in} frames in, {proc.frames_out} out; "
            f"rejected {proc.counters() or 'none'}; EMCY sent "
            f"{', '.join(f'{t.name}: {t.count}' for t in proc.status().emcy) or 'none'}",
            flush=True,
        )
    return 0
