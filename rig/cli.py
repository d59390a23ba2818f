"""The `rig` command: `rig sim` now; the processes register their subcommands here too."""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rig.controller.options import ControllerOptions
from rig.errors import BusError, BusyError, RigError, ScenarioError
from rig.plant_emulator.options import EmulatorOptions

DEFAULT_SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"
#: realtime: the emulator's priority under `rig up`
EMULATOR_RT_PRIORITY = 80


def _scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        "-s",
        type=Path,
        default=DEFAULT_SCENARIO,
        help="scenario TOML (default: scenarios/paper.toml)",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="override a scenario field, e.g. --set sim.delay=1 --set arm.elbow=up (repeatable)",
    )


def cmd_sim(args: argparse.Namespace) -> int:
    from rig.config import load
    from rig.offline.simulate import controllers, simulate
    from rig.tables import report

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
    from rig.plant_emulator.process import EmulatorProcess
    from rig.zenoh_session import Keys

    try:
        options = EmulatorOptions(
            nodes=distinct_nodes(args.nodes), clock=args.clock, timing=args.timing,
            truth_every=args.truth_every, rt_priority=args.rt_priority, cpu=args.cpu,
            listen_first=args.listen_first,
        )  # fmt: skip
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None
    with shell.process(args) as p:
        proc = EmulatorProcess(
            p.scenario, p.bus, options, session=p.session, keys=Keys(args.rig_id),
            telemetry_connect=p.telemetry_connect,
        )  # fmt: skip
        print(
            f"rig emulator: nodes {args.nodes[0]}, {args.nodes[1]} on {p.spec}, {args.clock}, "
            f"{args.timing} timing, scenario {p.scenario.name!r}"
            + ("" if p.session is None else f", Zenoh rig/{args.rig_id}/emulator"),
            flush=True,
        )
        proc.run(p.stop)
        print(
            f"rig emulator: stopped; {proc.frames_in} frames in, {proc.frames_out} out; "
            f"rejected {proc.core.counters() or 'none'}; EMCY sent "
            f"{', '.join(f'{t.name}: {t.count}' for t in proc.status().emcy) or 'none'}",
            flush=True,
        )
    return 0


def cmd_controller(args: argparse.Namespace) -> int:
    from rig import shell
    from rig.controller.core import HoldGains, Supervision
    from rig.controller.limits import CommandLimits
    from rig.controller.process import ControllerProcess
    from rig.drive.master import DriveError
    from rig.zenoh_session import Keys

    if args.settle is None:
        hold = HoldGains()
    else:  # checked here, before any bus or session is opened
        try:
            hold = HoldGains(settle_position=args.settle[0], settle_velocity=args.settle[1])
        except ValueError as exc:
            raise ScenarioError(f"--settle: {exc}") from None
    options = controller_options(args)
    with shell.process(args) as p:
        scenario = p.scenario
        proc = ControllerProcess(
            p.bus, options, link_lengths=scenario.arm.link_lengths, period=scenario.sim.period,
            session=p.session, keys=Keys(args.rig_id), hold=hold,
            supervision=Supervision.for_scenario(scenario, max_missing=options.max_missing),
            limits=CommandLimits.for_scenario(scenario), telemetry_connect=p.telemetry_connect,
            joints=scenario.drives.joints(),
        )  # fmt: skip
        print(f"rig controller: nodes {args.nodes[0]}, {args.nodes[1]} on {p.spec}, {args.clock}", flush=True)
        try:
            proc.run(p.stop)
        except DriveError as exc:
            print(f"rig controller: error: {exc}", file=sys.stderr, flush=True)
            return 1
        print(f"rig controller: stopped after {proc.cycles} cycles, {len(proc.summaries)} trials", flush=True)
    return 0


def controller_options(args: argparse.Namespace) -> ControllerOptions:
    """`rig controller`'s options from its command line (ScenarioError names what is wrong)."""
    try:
        return ControllerOptions(
            nodes=distinct_nodes(args.nodes), clock=args.clock, heartbeat_ms=args.heartbeat_ms,
            consumer_heartbeat_ms=args.consumer_heartbeat_ms, max_missing=args.max_missing,
            tpdo_timeout=args.tpdo_timeout, wait_for_drives=args.wait_for_drives,
            reset_faults=args.reset_faults, require_supervisor=not args.ignore_supervisor,
            publish_samples=not args.no_samples, rt_priority=args.rt_priority, spin_us=args.spin_us,
            canary=not args.no_canary, cpu=args.cpu, expected_nodes=tuple(args.expect_node),
            listen_first=args.listen_first, max_torque_percent=args.max_torque,
        ).stretched(args.watchdog_scale)  # fmt: skip
    except ValueError as exc:
        raise ScenarioError(str(exc)) from None


def cmd_probe(args: argparse.Namespace) -> int:
    """A dry run of the bring-up: SDO reads only, nothing written, the power stage never enabled."""
    import can

    from rig import shell
    from rig.config import load
    from rig.drive.master import Master
    from rig.drive.probe import Expectation, format_report, probe

    scenario = load(args.scenario, args.overrides)
    nodes = distinct_nodes(args.nodes)
    joints = scenario.drives.joints()
    expect = [
        Expectation(joint=joints[j], period=scenario.sim.period,
                    consumer_heartbeat_ms=args.consumer_heartbeat_ms, gear_field=f"drives.gear_ratio[{j}]")
        for j in (0, 1)
    ]  # fmt: skip
    spec, bus = shell.open_can(args)
    try:
        heard = listen_for_master(bus, nodes, args.listen_first)
        if heard:  # its SDO requests would stop a running rig (rig.drive.buswatch)
            raise BusError(f"another CANopen master is active on {spec}: {' and '.join(heard)}; "
                           "probe the drives when it has stopped")  # fmt: skip
        report = probe(Master(bus), nodes, expect, timeout=args.timeout)
    except can.CanError as exc:
        raise BusError(f"--can {spec}: {exc}") from None
    finally:
        bus.shutdown()
    print(f"rig probe: nodes {nodes[0]}, {nodes[1]} on {spec}, scenario {scenario.name!r}\n")
    print(format_report(report))
    return 0 if report.ok else 1


def listen_for_master(bus: Any, nodes: tuple[int, int], seconds: float) -> list[str]:
    """What another active master sends, heard on the bus for this long (rig.drive.buswatch)."""
    from rig.drive.buswatch import ForeignMaster
    from rig.drive.master import heard as frames_heard

    heard = ForeignMaster(nodes)
    for f in frames_heard(bus, seconds):
        heard.frame(f)
    return heard.heard()


def _probe_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from rig import shell

    p = sub.add_parser(
        "probe", help="read the drives over SDO (nothing written, never enabled): could the rig run?"
    )
    _scenario_args(p)
    shell.add_can_args(p)
    p.add_argument(
        "--nodes", type=node_id, nargs=2, default=[1, 2], metavar=("JOINT1", "JOINT2"),
        help="CANopen node ids of the two drives, in joint order (default: 1 2)",
    )  # fmt: skip
    p.add_argument(
        "--timeout", type=_seconds, default=0.5, metavar="S",
        help="wait this long for each SDO answer (default 0.5)",
    )  # fmt: skip
    p.add_argument(
        "--consumer-heartbeat-ms", type=_heartbeat_ms, default=500,
        help="the heartbeat watchdog the controller would write to 0x1016 (as rig controller; default 500)",
    )  # fmt: skip
    _listen_arg(p, "for another CANopen master first (probing beside a running rig would stop it)")
    p.set_defaults(func=cmd_probe)


def writable(out: Path) -> None:
    """The run file's folder exists (made if need be) and takes a file (raises ScenarioError)."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        probe = out.parent / f".{out.name}.probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        why = exc.strerror or str(exc)
        if isinstance(exc, FileExistsError) or (out.parent.exists() and not out.parent.is_dir()):
            why = "a part of that path is a file, not a folder"
        raise ScenarioError(f"cannot write the run's file {out}: {why}") from None


def _checked(convert: Callable[[str], Any], ok: Callable[[Any], bool], what: str) -> Callable[[str], Any]:
    """An argparse type: `convert` the text, then refuse what is not `ok`, saying what it must be."""

    def parse(text: str) -> Any:
        try:
            value = convert(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text} is not {what}") from None
        if not ok(value):
            raise argparse.ArgumentTypeError(f"{text} is not {what}")
        return value

    return parse


port = _checked(int, lambda n: 0 < n <= 0xFFFF, "a port (1..65535)")
node_id = _checked(int, lambda n: 1 <= n <= 127, "a CANopen node id (1..127)")
#: a percentage of rated torque; at most 0x6072's range in per mille
percent = _checked(float, lambda v: 0 < v <= 3276.7, "a percentage in (0, 3276.7]")
_seconds = _checked(float, lambda t: math.isfinite(t) and t > 0, "a number of seconds > 0")
#: a heartbeat time as 0x1016 holds it
_heartbeat_ms = _checked(int, lambda n: 0 <= n <= 0xFFFF, "a heartbeat time in ms (0..65535)")


def distinct_nodes(nodes: list[int]) -> tuple[int, int]:
    if len(set(nodes)) != len(nodes):
        raise ScenarioError(f"--nodes {' '.join(map(str, nodes))}: the two drives need distinct node ids")
    return nodes[0], nodes[1]


def _default_out(scenario_name: str, controller: str) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return Path("runs") / f"{scenario_name}-{controller}-{stamp}.mcap"


def cmd_supervisor(args: argparse.Namespace) -> int:
    from rig import shell
    from rig.config import load
    from rig.scenario import controllers
    from rig.supervisor.run import Options, Silence, Supervisor, print_tables, retry_lines
    from rig.zenoh_session import Keys, open_session

    scenario = load(args.scenario, args.overrides)
    (controller,) = controllers(scenario, [args.controller])
    listen, connect = shell.zenoh_endpoints(args, listen_default=True)  # a bad --zenoh-config fails here
    out = args.out or _default_out(scenario.name, controller.name)
    writable(out)
    scenario_text = args.scenario.read_bytes()
    stop = shell.stop_on_signals()
    session = open_session(listen, connect, config_file=args.zenoh_config)
    live = _live_view(args)
    options = Options(
        continue_on_abort=args.continue_on_abort, quiet=args.quiet, use_emulator=args.emulator,
        attempts=args.attempts, silences=tuple(Silence(*f) for f in args.inject_silence),
    )  # fmt: skip
    sup = Supervisor(session, Keys(args.rig_id), scenario, controller, out, scenario_text, options, live=live)
    broken = None
    try:
        summaries = sup.run(stop)
    except BusyError:
        out.unlink(missing_ok=True)  # a refused run leaves no file
        raise
    finally:
        broken = sup.close()
        session.close()
        if live is not None:
            live.close()
    print()
    print_tables(scenario, controller.name, summaries)
    print("\n".join(retry_lines(sup.retries)))
    counts = ", ".join(f"{k} {v}" for k, v in sorted(sup.log.written.items()))
    print(f"\nMCAP: {out} ({out.stat().st_size / 1e6:.1f} MB; {counts})")
    if broken is not None:
        print(f"rig supervisor: error: the log is unfinished: {broken}; "
              f"`rig report {out}` reads what it holds", file=sys.stderr)  # fmt: skip
        return 1
    complete = len(summaries) == len(scenario.iteration_numbers) and not any(s.aborted for s in summaries)
    return 0 if complete else 3


def _live_view(args: argparse.Namespace) -> Any:
    """The Foxglove live view --live asks for (rig.supervisor.live.Live), or None."""
    if args.live is None:
        return None
    from rig.supervisor.live import Live

    live = Live(args.live_host, args.live)
    print(f"live: {live.url} (Foxglove: Open connection, Foxglove WebSocket; "
          f"then the layout foxglove/rig-layout.json)", flush=True)  # fmt: skip
    return live


def cmd_up(args: argparse.Namespace) -> int:
    """The whole rig: emulator, controller and supervisor as three processes (rig.launcher)."""
    from rig import launcher, shell
    from rig.config import load
    from rig.scenario import controllers
    from rig.zenoh_session import config

    # what the children would fail on fails here, before anything starts, in one line
    scenario = load(args.scenario, args.overrides)
    controllers(scenario, [args.controller])
    if args.zenoh_config is not None:
        config(config_file=args.zenoh_config)
    spec = shell.can_spec(args.can, args.rig_id)
    shell.check_can(spec)
    hub = f"tcp/127.0.0.1:{args.zenoh_port or shell.free_port()}"
    out = args.out or _default_out(scenario.name, args.controller)
    writable(out)
    logs = {n: out.with_suffix(f".{n}.log") for n in ("emulator", "controller")}
    print(f"rig up: CAN {spec}, Zenoh hub {hub}, {args.clock}; logs beside {out}", flush=True)
    run = launcher.Launch(launcher.commands(args, spec, hub, out), logs, out)
    run.start()
    return run.run()


def cmd_report(args: argparse.Namespace) -> int:
    from rig.supervisor import report
    from rig.tables import report as tables

    if not args.run.exists():
        print(f"rig report: error: no such file {args.run}", file=sys.stderr)
        return 1
    data = report.read(args.run)
    if data.error:
        print(f"rig report: warning: {args.run} is damaged ({data.error}); reporting what could be read",
              file=sys.stderr)  # fmt: skip
    results = report.iteration_results(data)
    if not results:
        print(f"rig report: error: no controller samples in {args.run}", file=sys.stderr)
        return 1
    name = report.controller_name(data)
    wanted = [i for i in report.report_iterations(data) if any(r.iteration == i for r in results)]
    n = sum(len(v) for v in data.samples.values())
    its = f"iterations {results[0].iteration}..{results[-1].iteration}"
    print(f"{args.run}: {name}, {its}, {n} samples (tables computed from the samples)\n")
    print(tables.text([tables.ControllerRun(name, results)], wanted))
    if not args.no_figures:
        out = args.figures or args.run.with_suffix("")
        for p in report.figures(data, out, name):
            print(f"wrote {p}")
    return 2 if data.error else 0


def _watchdog_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--watchdog-scale",
        type=float,
        default=1.0,
        metavar="F",
        help="stretch the drives' master-heartbeat watchdog, the lockstep wait for "
        "TPDOs and the waits for the drives at start-up, by F (for very slow hosts such as "
        "software-emulated VMs; default 1)",
    )


def _option(p: argparse.ArgumentParser, flag: str, options: object, help: str, **kw: Any) -> None:
    """A flag whose default is the field of its name in `options` (--spin-us: spin_us), said at
    the end of its help; its type is the default's unless given."""
    default = getattr(options, flag.lstrip("-").replace("-", "_"))
    shown = f"{default:g}" if isinstance(default, float) else str(default)
    kw.setdefault("type", type(default))
    p.add_argument(flag, default=default, help=f"{help} (default {shown})", **kw)


def _spin_arg(p: argparse.ArgumentParser) -> None:
    what = "realtime: spin this long before each deadline instead of sleeping"
    _option(p, "--spin-us", ControllerOptions, what, metavar="US")


def _live_args(p: argparse.ArgumentParser) -> None:
    from rig.supervisor.live import DEFAULT_HOST, DEFAULT_PORT

    p.add_argument(
        "--live", type=port, nargs="?", const=DEFAULT_PORT, default=None, metavar="PORT",
        help=f"serve the run to Foxglove while it runs (Foxglove WebSocket, default port {DEFAULT_PORT})",
    )  # fmt: skip
    p.add_argument(
        "--live-host", default=DEFAULT_HOST,
        help=f"where the live view listens (default {DEFAULT_HOST}: this machine only)",
    )  # fmt: skip


def _max_torque_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--max-torque", type=percent, default=None, metavar="PERCENT",
        help="cap every torque command at PERCENT %% of each drive's rated torque (0x6076), for a "
        "careful first run on a real arm (default: the drives' own maximum, 0x6072)",
    )  # fmt: skip


def _listen_arg(p: argparse.ArgumentParser, what: str) -> None:
    from rig.drive.buswatch import LISTEN_FIRST

    p.add_argument(
        "--listen-first", type=float, default=LISTEN_FIRST, metavar="S",
        help=f"listen this long {what}, and refuse to start if it hears them (default {LISTEN_FIRST:g}; "
        "0: not)",
    )  # fmt: skip


def _cpu_arg(p: argparse.ArgumentParser) -> None:
    what = "realtime: pin the loop to this CPU of those allowed (-1: the last)"
    _option(p, "--cpu", ControllerOptions, what, metavar="N")


def _attempt_args(p: argparse.ArgumentParser) -> None:
    from rig.supervisor.run import Options

    what = ("tries per iteration: a trial stopped by a timing or drive fault is reset and run again, the "
            "learning memory unchanged (1: no retry)")  # fmt: skip
    _option(p, "--attempts", Options, what, metavar="N")
    p.add_argument(
        "--inject-silence", type=int, nargs=3, action="append", default=[],
        metavar=("ITERATION", "AT", "SYNCS"),
        help="test the recovery: the emulated drives answer nothing for SYNCS SYNCs from SYNC AT of "
        "ITERATION's first attempt (repeatable)",
    )  # fmt: skip


def _process_parser(
    sub: argparse._SubParsersAction[argparse.ArgumentParser], name: str, what: str,
    d: ControllerOptions | EmulatorOptions,
) -> argparse.ArgumentParser:  # fmt: skip
    """What the emulator's and the controller's command lines share: scenario, CAN, Zenoh, the
    clock and the drives' node ids."""
    from rig import shell

    p = sub.add_parser(name, help=what)
    _scenario_args(p)
    shell.add_can_args(p)
    shell.add_zenoh_args(p)
    p.add_argument("--clock", choices=["lockstep", "realtime"], default=d.clock)
    p.add_argument(
        "--nodes", type=node_id, nargs=2, default=list(d.nodes), metavar=("JOINT1", "JOINT2"),
        help=f"CANopen node ids of the two drives (default: {d.nodes[0]} {d.nodes[1]})",
    )  # fmt: skip
    return p


def _controller_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    d = ControllerOptions()
    p = _process_parser(sub, "controller", "the 1 kHz CANopen master running the learning law", d)
    _option(p, "--heartbeat-ms", d, "master heartbeat period", metavar="MS")
    watchdog = "drives fault if the master's heartbeat is missing this long (0x1016)"
    _option(p, "--consumer-heartbeat-ms", d, watchdog, metavar="MS")
    _option(p, "--max-missing", d, "stop after this many cycles without TPDOs", metavar="N")
    _option(p, "--tpdo-timeout", d, "lockstep: seconds to wait for a cycle's TPDOs", metavar="S")
    p.add_argument("--reset-faults", action="store_true", help="clear drive faults at bring-up")
    _max_torque_arg(p)
    p.add_argument(
        "--expect-node", type=node_id, action="append", default=[], metavar="N",
        help="another node whose heartbeat may be on the bus, such as an I/O module (repeatable; "
        "any other heartbeat stops the drives)",
    )  # fmt: skip
    _listen_arg(p, "for another CANopen master before it takes the bus")
    from rig.controller.core import HoldGains

    hold = HoldGains()
    p.add_argument(
        "--settle", type=float, nargs=2, default=None, metavar=("RAD", "RAD_PER_S"),
        help=f"a move has settled when every joint is this near its target and this slow for "
        f"{hold.settle_cycles} cycles (default {hold.settle_position:g} {hold.settle_velocity:g}); "
        "loosen it for noisy encoders",
    )  # fmt: skip
    _option(p, "--wait-for-drives", d, "wait this long for the drives to answer at start-up, s", metavar="S")
    p.add_argument("--ignore-supervisor", action="store_true",
                   help="keep driving if the supervisor disappears (default: quick stop)")  # fmt: skip
    p.add_argument("--no-samples", action="store_true", help="do not publish per-cycle samples")
    _option(p, "--rt-priority", d, "SCHED_FIFO priority in realtime", metavar="P")
    _spin_arg(p)
    _cpu_arg(p)
    p.add_argument(
        "--no-canary", action="store_true",
        help="realtime: no canary beside the loop (late cycles then cannot be told from machine stalls)",
    )  # fmt: skip
    _watchdog_arg(p)
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=cmd_controller)


def _sim_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("sim", help="offline simulation: the paper's tables for each controller")
    _scenario_args(p)
    p.add_argument(
        "--controller",
        "-c",
        action="append",
        metavar="NAME",
        help="run only this controller of the scenario (repeatable; default: all)",
    )
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="per-iteration results as JSON")
    out.add_argument("--csv", action="store_true", help="per-iteration results as CSV")
    p.add_argument("--strict", action="store_true", help="exit with status 2 if any run diverged")
    p.set_defaults(func=cmd_sim)


def _emulator_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    d = EmulatorOptions()
    p = _process_parser(sub, "emulator", "the plant emulator: two CiA 402 drives and the arm, on CAN", d)
    p.add_argument(
        "--timing", choices=["cia402", "ideal"], default=d.timing,
        help="cia402: torque acts from the next SYNC; ideal: over the current period (lockstep only)",
    )  # fmt: skip
    _option(p, "--truth-every", d, "publish ground truth every N SYNCs", metavar="N")
    _option(p, "--rt-priority", d, "realtime: SCHED_FIFO priority of the bus thread (0: normal scheduling)",
            metavar="P")  # fmt: skip
    _cpu_arg(p)
    _listen_arg(p, "for drives with its node ids before it boots its own")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=cmd_emulator)


def _run_controller_arg(p: argparse.ArgumentParser) -> None:
    from rig.config import DEFAULT_CONTROLLER

    p.add_argument("--controller", "-c", default=DEFAULT_CONTROLLER,
                   help=f"which of the scenario's controllers (default {DEFAULT_CONTROLLER})")  # fmt: skip


def _supervisor_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from rig import shell
    from rig.supervisor.run import Options

    p = sub.add_parser("supervisor", help="runs the iterations over Zenoh and logs the run to MCAP")
    _scenario_args(p)
    shell.add_zenoh_args(p, listen_default=True)
    _run_controller_arg(p)
    p.add_argument(
        "--out", type=Path, default=None, help="MCAP file (default runs/<scenario>-<controller>-<time>.mcap)"
    )
    p.add_argument(
        "--continue-on-abort", action="store_true", help="re-enable and go on after an aborted iteration"
    )
    p.add_argument(
        "--emulator", choices=["auto", "yes", "no"], default=Options.use_emulator,
        help=f"use the emulator's reset for exact starts (auto: if one is alive; default "
        f"{Options.use_emulator})",
    )  # fmt: skip
    p.add_argument("-q", "--quiet", action="store_true", help="no progress table")
    _attempt_args(p)
    _live_args(p)
    p.set_defaults(func=cmd_supervisor)


def _up_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from rig import shell

    p = sub.add_parser("up", help="the whole rig: emulator, controller and supervisor, then the tables")
    _scenario_args(p)
    shell.add_can_args(p)
    _run_controller_arg(p)
    p.add_argument("--clock", choices=["lockstep", "realtime"], default=ControllerOptions.clock)
    p.add_argument("--timing", choices=["cia402", "ideal"], default=EmulatorOptions.timing)
    p.add_argument("--rig-id", default="rig")
    p.add_argument(
        "--zenoh-port", type=port, default=None,
        help="the supervisor's hub port on 127.0.0.1 (default: a free one, printed)",
    )  # fmt: skip
    shell.add_zenoh_config_arg(p, "; given to all three processes")
    p.add_argument("--out", type=Path, default=None)
    _watchdog_arg(p)
    _spin_arg(p)
    p.add_argument(
        "--emulator-rt-priority", type=int, default=EMULATOR_RT_PRIORITY, metavar="P",
        help=f"realtime: the emulator's SCHED_FIFO priority (0: normal; "
        f"default {EMULATOR_RT_PRIORITY})",
    )  # fmt: skip
    _attempt_args(p)
    _max_torque_arg(p)
    _live_args(p)
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=cmd_up)


def _report_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("report", help="the paper's tables and figures from a run's MCAP file")
    p.add_argument("run", type=Path, help="the run's .mcap file")
    p.add_argument(
        "--figures", type=Path, default=None, help="folder for the PNG figures (default: beside the run)"
    )
    p.add_argument("--no-figures", action="store_true")
    p.set_defaults(func=cmd_report)


def _schemas_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("schemas", help="check (or --write) the generated files in schemas/")
    p.add_argument("--write", action="store_true", help="regenerate them")
    p.set_defaults(func=cmd_schemas)


def build_parser() -> argparse.ArgumentParser:
    """The `rig` command: each subcommand's parser is its own function, with its defaults from
    the options it fills."""
    parser = argparse.ArgumentParser(
        prog="rig",
        description="Hardware-in-the-loop rig for iterative learning control in task space.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    commands = (_sim_parser, _emulator_parser, _controller_parser, _supervisor_parser, _up_parser,
                _probe_parser, _report_parser, _schemas_parser)  # fmt: skip
    for add in commands:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except RigError as exc:  # expected: one line; anything else is a bug and keeps its traceback
        print(f"rig {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # the reader went away (`rig sim --json | head`): stop quietly, as command-line tools do;
        # stdout goes to /dev/null so that the interpreter's final flush does not fail again
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141  # 128 + SIGPIPE, as a shell reports a tool killed by it


if __name__ == "__main__":
    sys.exit(main())
