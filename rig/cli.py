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
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except (ScenarioError, KeyError) as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"rig {args.command}: error: {msg}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
