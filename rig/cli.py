"""The `rig` command: `rig sim` now; the processes register their subcommands here too."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from rig.config import ScenarioError

DEFAULT_SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario", "-s", type=Path, default=DEFAULT_SCENARIO,
        help="scenario TOML (default: scenarios/paper.toml)",
    )  # fmt: skip
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
        help="override a scenario field, e.g. --set sim.delay=1 --set arm.elbow=up (repeatable)",
    )  # fmt: skip


def cmd_sim(args: argparse.Namespace) -> int:
    from rig.config import load
    from rig.offline import report
    from rig.offline.simulate import controllers, simulate

    scenario = load(args.scenario, args.overrides)
    chosen = controllers(scenario, args.controller or None)
    t0 = time.perf_counter()
    runs = [report.ControllerRun(c.name, simulate(scenario, c).iterations) for c in chosen]
    elapsed = time.perf_counter() - t0
    if args.json:
        print(report.as_json(runs))
    elif args.csv:
        sys.stdout.write(report.as_csv(runs))
    else:
        s = scenario.sim
        its = scenario.iteration_numbers
        print(
            f"scenario {scenario.name!r} ({args.scenario}): iterations {its.start}..{its.stop - 1}, "
            f"T = {s.period * 1e3:g} ms, {s.integrator} x{s.substeps}, delay {s.delay}, "
            f"saturate {'on' if s.saturate else 'off'}, quantise {'on' if s.quantise else 'off'}; "
            f"simulated in {elapsed:.2f} s\n"
        )
        print(report.text(runs, scenario.iterations.report))
    return 2 if any(r.diverged for r in runs) and args.strict else 0


def cmd_schemas(args: argparse.Namespace) -> int:
    from rig import schemas

    if args.write:
        for p in schemas.write():
            print(f"wrote {p.relative_to(schemas.ROOT)}")
        return 0
    stale = schemas.drift()
    for rel in stale:
        print(f"{rel} is out of date: run `rig schemas --write`", file=sys.stderr)
    if not stale:
        print(f"{len(schemas.GENERATED)} generated files up to date")
    return 1 if stale else 0


def cmd_emulator(args: argparse.Namespace) -> int:
    from rig import shell
    from rig.config import load
    from rig.plant_emulator.core import Clock, Timing
    from rig.plant_emulator.process import EmulatorProcess
    from rig.zenoh_session import Keys, open_session

    shell.setup_logging(args.verbose)
    scenario = load(args.scenario, args.overrides)
    stop = shell.stop_on_signals()
    spec, bus = shell.open_can(args)
    session = None
    try:
        if not args.no_zenoh:
            listen, connect = shell.zenoh_endpoints(args, listen_default=True)
            session = open_session(listen, connect)
        proc = EmulatorProcess(
            scenario, bus, Clock(args.clock), Timing(args.timing), tuple(args.nodes),
            session=session, keys=Keys(args.rig_id), truth_every=args.truth_every,
        )  # fmt: skip
        print(
            f"rig emulator: nodes {args.nodes[0]}, {args.nodes[1]} on {spec}, {args.clock}, "
            f"{args.timing} timing, scenario {scenario.name!r}"
            + ("" if session is None else f", Zenoh rig/{args.rig_id}/emulator"),
            flush=True,
        )
        proc.run(stop)
        print(f"rig emulator: stopped; {proc.frames_in} frames in, {proc.frames_out} out; "
              f"rejected {proc.core.counters() or 'none'}", flush=True)  # fmt: skip
    finally:
        if session is not None:
            session.close()
        bus.shutdown()
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rig",
        description="Hardware-in-the-loop rig for iterative learning control in task space.",
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("sim", help="offline simulation: the paper's tables for each controller")
    _scenario_args(p)
    p.add_argument(
        "--controller", "-c", action="append", metavar="NAME",
        help="run only this controller of the scenario (repeatable; default: all)",
    )  # fmt: skip
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="per-iteration results as JSON")
    out.add_argument("--csv", action="store_true", help="per-iteration results as CSV")
    p.add_argument("--strict", action="store_true", help="exit with status 2 if any run diverged")
    p.set_defaults(func=cmd_sim)

    from rig import shell

    p = sub.add_parser("emulator", help="the plant emulator: two CiA 402 drives and the arm, on CAN")
    _scenario_args(p)
    shell.add_can_args(p)
    shell.add_zenoh_args(p, listen_default=True)
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument(
        "--timing",
        choices=["cia402", "ideal"],
        default="cia402",
        help="cia402: torque acts from the next SYNC; ideal: over the current period (lockstep only)",
    )
    p.add_argument(
        "--nodes",
        type=int,
        nargs=2,
        default=[1, 2],
        metavar=("JOINT1", "JOINT2"),
        help="CANopen node ids of the two drives (default: 1 2)",
    )
    p.add_argument(
        "--truth-every",
        type=int,
        default=1,
        metavar="N",
        help="publish ground truth every N SYNCs (default: 1)",
    )
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=cmd_emulator)

    p = sub.add_parser("schemas", help="check (or --write) the generated files in schemas/")
    p.add_argument("--write", action="store_true", help="regenerate them")
    p.set_defaults(func=cmd_schemas)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ScenarioError, KeyError, ValueError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"rig {args.command}: error: {msg}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
