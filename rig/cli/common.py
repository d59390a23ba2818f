"""What the `rig` subcommands share: the scenario arguments, checked argparse types, flags whose
defaults are an options field, and the run file's path."""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rig.controller.options import ControllerOptions
from rig.controller.timing import LATE_NS
from rig.errors import ScenarioError
from rig.plant_emulator.options import EmulatorOptions
from rig.vocabulary import Clock, words

if TYPE_CHECKING:
    from rig.config import Scenario

DEFAULT_SCENARIO = Path(__file__).resolve().parents[2] / "scenarios" / "paper.toml"


def scenario_args(p: argparse.ArgumentParser) -> None:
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


def checked(convert: Callable[[str], Any], ok: Callable[[Any], bool], what: str) -> Callable[[str], Any]:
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


port = checked(int, lambda n: 0 < n <= 0xFFFF, "a port (1..65535)")


node_id = checked(int, lambda n: 1 <= n <= 127, "a CANopen node id (1..127)")


#: a percentage of rated torque; at most 0x6072's range in per mille
percent = checked(float, lambda v: 0 < v <= 3276.7, "a percentage in (0, 3276.7]")


seconds = checked(float, lambda t: math.isfinite(t) and t > 0, "a number of seconds > 0")


#: a heartbeat time as 0x1016 holds it
heartbeat_ms = checked(int, lambda n: 0 <= n <= 0xFFFF, "a heartbeat time in ms (0..65535)")


def joint_nodes(nodes: list[int] | None, scenario: Scenario) -> tuple[int, ...]:
    """The drives' node ids: --nodes, one per joint in the arm's order, or the scenario's
    [[joints]] (ScenarioError for the wrong count or an id repeated on one bus)."""
    if nodes is None:
        return scenario.nodes
    shown = " ".join(map(str, nodes))
    if len(nodes) != scenario.n:
        names = ", ".join(scenario.joint_names)
        raise ScenarioError(f"--nodes {shown}: the arm has {scenario.n} joints ({names})")
    try:
        scenario.bus_layout(tuple(nodes))
    except ValueError as exc:
        raise ScenarioError(f"--nodes {shown}: {exc}") from None
    return tuple(nodes)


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


def default_out(scenario_name: str, controller: str) -> Path:
    """The run's file by default; run_files makes it unique (two runs in one second)."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime())
    return Path("runs") / f"{scenario_name}-{controller}-{stamp}.mcap"


#: runs of one second with one default name: -2, -3, ... up to this many
NUMBERED = 1000


def run_files(out: Path, logs: tuple[str, ...], numbered: bool) -> tuple[Path, dict[str, Path]]:
    """A run's file and its logs beside it (NAME.mcap, NAME.<log>.log), none of them another
    run's: the logs are created here, exclusively (O_EXCL), and the run's file must not exist (its
    writer creates it exclusively too). numbered: the default name, made unique by a number where
    another run has it; else a name given that is taken is a ScenarioError."""
    for n in range(1, NUMBERED + 1):
        candidate = out if n == 1 else out.with_name(f"{out.stem}-{n}{out.suffix}")
        paths = {name: candidate.with_suffix(f".{name}.log") for name in logs}
        made: list[Path] = []
        try:
            if candidate.exists():
                raise FileExistsError(candidate)
            for p in paths.values():
                os.close(os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644))
                made.append(p)
        except FileExistsError as exc:
            for p in made:
                p.unlink(missing_ok=True)
            if not numbered:
                taken = exc.filename or (exc.args[0] if exc.args else candidate)
                raise ScenarioError(
                    f"{taken} exists: a run never writes over another's files (give another --out)"
                ) from None
            continue
        except OSError as exc:
            why = exc.strerror or str(exc)
            raise ScenarioError(f"cannot write the run's files beside {candidate}: {why}") from None
        return candidate, paths
    raise ScenarioError(f"{NUMBERED} runs named {out.stem}-N already: give --out")


def option(p: argparse.ArgumentParser, flag: str, options: object, help: str, **kw: Any) -> None:
    """A flag whose default is the field of its name in `options` (--spin-us: spin_us), said at
    the end of its help; its type is the default's unless given."""
    default = getattr(options, flag.lstrip("-").replace("-", "_"))
    shown = f"{default:g}" if isinstance(default, float) else str(default)
    kw.setdefault("type", type(default))
    p.add_argument(flag, default=default, help=f"{help} (default {shown})", **kw)


#: --watchdog-scale's bound: the software-emulated VM needs 20
MAX_WATCHDOG_SCALE = 1000.0


#: what --watchdog-scale stretches in the controller
CONTROLLER_WAITS = (
    "the drives' master-heartbeat watchdog, the lockstep wait for TPDOs and the waits for the "
    "drives at start-up"
)
#: ... and in the supervisor
SUPERVISOR_WAITS = (
    "waits for the controller and the emulator, for their settling and for each trial's summary"
)


def watchdog_arg(p: argparse.ArgumentParser, what: str = CONTROLLER_WAITS) -> None:
    p.add_argument(
        "--watchdog-scale",
        type=checked(
            float,
            lambda f: 0 < f <= MAX_WATCHDOG_SCALE,
            f"a number above 0 and at most {MAX_WATCHDOG_SCALE:g}",
        ),
        default=1.0,
        metavar="F",
        help=f"stretch {what}, by F (for very slow hosts such as software-emulated VMs; default 1)",
    )


def spin_arg(p: argparse.ArgumentParser) -> None:
    what = "realtime: spin this long before each deadline instead of sleeping"
    option(p, "--spin-us", ControllerOptions, what, metavar="US")


def max_late_arg(p: argparse.ArgumentParser) -> None:
    what = (
        "realtime: stop a trial (retried as a timing fault) once more than this share of its "
        f"periods came late by over {LATE_NS / 1e6:.1f} ms or were overrun"
    )
    share = checked(float, lambda f: 0 < f <= 1, "a share above 0 and at most 1 (0.05: 5 %)")
    option(p, "--max-late", ControllerOptions, what, metavar="SHARE", type=share)


def cpu_arg(p: argparse.ArgumentParser) -> None:
    what = "realtime: pin the loop to this CPU of those allowed (-1: the last)"
    option(p, "--cpu", ControllerOptions, what, metavar="N")


def live_args(p: argparse.ArgumentParser) -> None:
    from rig.supervisor.live import DEFAULT_HOST, DEFAULT_PORT

    p.add_argument(
        "--live",
        type=port,
        nargs="?",
        const=DEFAULT_PORT,
        default=None,
        metavar="PORT",
        help=f"serve the run to Foxglove while it runs (Foxglove WebSocket, default port {DEFAULT_PORT})",
    )
    p.add_argument(
        "--live-host",
        default=DEFAULT_HOST,
        help=f"where the live view listens (default {DEFAULT_HOST}: this machine only)",
    )


def max_torque_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--max-torque",
        type=percent,
        default=None,
        metavar="PERCENT",
        help="cap every torque command at PERCENT %% of each drive's rated torque (0x6076), for a "
        "careful first run on a real arm (default: the drives' own maximum, 0x6072)",
    )


def listen_arg(p: argparse.ArgumentParser, what: str) -> None:
    from rig.drive.buswatch import LISTEN_FIRST

    p.add_argument(
        "--listen-first",
        type=float,
        default=LISTEN_FIRST,
        metavar="S",
        help=f"listen this long {what}, and refuse to start if it hears them (default {LISTEN_FIRST:g}; "
        "0: not)",
    )


def attempt_args(p: argparse.ArgumentParser) -> None:
    from rig.supervisor.run import Options

    what = (
        "tries per iteration: a trial stopped by a timing or drive fault is reset and run again, the "
        "learning memory unchanged (1: no retry)"
    )
    option(p, "--attempts", Options, what, metavar="N")
    p.add_argument(
        "--inject-silence",
        type=int,
        nargs=3,
        action="append",
        default=[],
        metavar=("ITERATION", "AT", "SYNCS"),
        help="test the recovery: the emulated drives answer nothing for SYNCS SYNCs from SYNC AT of "
        "ITERATION's first attempt (repeatable)",
    )


def process_parser(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    name: str,
    what: str,
    d: ControllerOptions | EmulatorOptions,
) -> argparse.ArgumentParser:
    """What the emulator's and the controller's command lines share: scenario, CAN, Zenoh, the
    clock and the drives' node ids."""
    from rig import shell

    p = sub.add_parser(name, help=what)
    scenario_args(p)
    shell.add_can_args(p)
    shell.add_zenoh_args(p)
    p.add_argument("--clock", choices=words(Clock), default=d.clock)
    nodes_arg(p)
    return p


def nodes_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--nodes",
        type=node_id,
        nargs="+",
        default=None,
        metavar="NODE",
        help="CANopen node ids of the drives, one per joint in the arm's order (default: the scenario's "
        "[[joints]] node, or 1, 2, ...)",
    )


def run_controller_arg(p: argparse.ArgumentParser) -> None:
    from rig.config import DEFAULT_CONTROLLER

    p.add_argument(
        "--controller",
        "-c",
        default=DEFAULT_CONTROLLER,
        help=f"which of the scenario's controllers (default {DEFAULT_CONTROLLER})",
    )


def buses_fit(
    scenario: Scenario,
    clock: str,
    heartbeat_ms: int | None = None,
    nodes: tuple[int, ...] | None = None,
    consumer_heartbeat_ms: int | None = None,
) -> list[str]:
    """Each bus's load, a line each (rig.drive.budget). In realtime a bus over [bus].load_limit,
    or a period the drives' heartbeat watchdog cannot follow (rig.scenario.period_refusal), is
    refused (ScenarioError) before anything starts; in lockstep, which keeps no wire's time, it
    is said."""
    from rig.scenario import bus_lines, period_refusal

    said, refused = bus_lines(scenario, heartbeat_ms, nodes)
    if (line := period_refusal(scenario, heartbeat_ms, consumer_heartbeat_ms)) is not None:
        refused.insert(0, line)
    if refused and clock == Clock.REALTIME:
        raise ScenarioError(refused[0])
    return said + [f"  (a realtime run would be refused: {line})" for line in refused]
