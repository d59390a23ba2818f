"""`rig supervisor`: the iterations over Zenoh, logged to MCAP."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from rig.cli.common import (
    SUPERVISOR_WAITS,
    attempt_args,
    default_out,
    live_args,
    run_controller_arg,
    run_files,
    scenario_args,
    watchdog_arg,
    writable,
)
from rig.errors import BusyError


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from rig import shell
    from rig.supervisor.run import Options

    p = sub.add_parser("supervisor", help="runs the iterations over Zenoh and logs the run to MCAP")
    scenario_args(p)
    shell.add_zenoh_args(p, listen_default=True)
    run_controller_arg(p)
    p.add_argument(
        "--out", type=Path, default=None, help="MCAP file (default runs/<scenario>-<controller>-<time>.mcap)"
    )
    p.add_argument(
        "--continue-on-abort", action="store_true", help="re-enable and go on after an aborted iteration"
    )
    p.add_argument(
        "--emulator",
        choices=["auto", "yes", "no"],
        default=Options.use_emulator,
        help=f"use the emulator's reset for exact starts (auto: if one is alive; default "
        f"{Options.use_emulator})",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress table")
    watchdog_arg(p, f"the {SUPERVISOR_WAITS}")
    attempt_args(p)
    live_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from rig import shell
    from rig.config import load
    from rig.scenario import controllers
    from rig.supervisor.run import Options, Silence, Supervisor, late_lines, print_tables, retry_lines
    from rig.zenoh_session import Keys, open_session

    scenario = load(args.scenario, args.overrides)
    (controller,) = controllers(scenario, [args.controller])
    listen, connect = shell.zenoh_endpoints(args, listen_default=True)  # a bad --zenoh-config fails here
    out = args.out or default_out(scenario.name, controller.name)
    writable(out)
    if args.out is None:
        out, _ = run_files(out, (), numbered=True)
    scenario_text = args.scenario.read_bytes()
    stop = shell.stop_on_signals()
    session = open_session(listen, connect, config_file=args.zenoh_config)
    live = _live_view(args, out)
    options = Options(
        continue_on_abort=args.continue_on_abort,
        quiet=args.quiet,
        use_emulator=args.emulator,
        attempts=args.attempts,
        silences=tuple(Silence(*f) for f in args.inject_silence),
    ).stretched(args.watchdog_scale)
    sup = Supervisor(session, Keys(args.rig_id), scenario, controller, out, scenario_text, options, live=live)
    broken = live_left = None
    try:
        summaries = sup.run(stop)
    except BusyError:
        out.unlink(missing_ok=True)  # a refused run leaves no file
        raise
    finally:
        broken = sup.close()
        session.close()
        if live is not None:
            live_left = live.close()  # bounded: a viewer that stopped reading is left behind
    print()
    print_tables(scenario, controller.name, summaries)
    print("\n".join(retry_lines(sup.retries) + late_lines(summaries)))
    counts = ", ".join(f"{k} {v}" for k, v in sorted(sup.log.written.items()))
    print(f"\nMCAP: {out} ({out.stat().st_size / 1e6:.1f} MB; {counts})")
    if live_left is not None:
        print(f"live view: {live_left}", file=sys.stderr)
    if foreign := sup.intake.report():
        print(f"foreign messages, not the run's: {'; '.join(foreign)}")
    if broken is not None:
        print(
            f"rig supervisor: error: the log is unfinished: {broken}; `rig report {out}` reads what it holds",
            file=sys.stderr,
        )
        return 1
    complete = len(summaries) == len(scenario.iteration_numbers) and not any(s.aborted for s in summaries)
    return 0 if complete else 3


def _live_view(args: argparse.Namespace, out: Path) -> Any:
    """The Foxglove live view --live asks for (rig.supervisor.live.Live), or None."""
    if args.live is None:
        return None
    from rig.supervisor.live import Live
    from rig.supervisor.mcap_log import ONE_SHOT_TOPICS
    from rig.supervisor.run import layout_path

    live = Live(args.live_host, args.live, latched=ONE_SHOT_TOPICS)
    print(
        f"live: {live.url} (Foxglove: Open connection, Foxglove WebSocket; "
        f"then the layout {layout_path(out)})",
        flush=True,
    )
    return live
