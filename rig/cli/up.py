"""`rig up`: the whole rig, its three processes started and stopped by rig.launcher."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from rig.cli.common import (
    CONTROLLER_WAITS,
    SUPERVISOR_WAITS,
    attempt_args,
    buses_fit,
    default_out,
    live_args,
    max_late_arg,
    max_torque_arg,
    port,
    run_controller_arg,
    run_files,
    scenario_args,
    spin_arg,
    watchdog_arg,
    writable,
)
from rig.controller.options import ControllerOptions
from rig.plant_emulator.options import EmulatorOptions
from rig.runtime.realtime import SHARED_CPU_DRIVE_RATE, allowed_cpus, emulator_cpu
from rig.vocabulary import Clock, Timing, words

if TYPE_CHECKING:
    from rig.config import Scenario

#: realtime: the emulator's priority under `rig up`
EMULATOR_RT_PRIORITY = 80


def cpu_choice(text: str) -> int | str:
    """--emulator-cpu: a CPU's index, or auto."""
    if text == "auto":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a CPU index or auto: {text!r}") from None


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from rig import shell

    p = sub.add_parser("up", help="the whole rig: emulator, controller and supervisor, then the tables")
    scenario_args(p)
    shell.add_can_args(p)
    run_controller_arg(p)
    p.add_argument("--clock", choices=words(Clock), default=ControllerOptions.clock)
    p.add_argument("--timing", choices=words(Timing), default=EmulatorOptions.timing)
    p.add_argument("--rig-id", default="rig")
    p.add_argument(
        "--zenoh-port",
        type=port,
        default=None,
        help="the supervisor's hub port on 127.0.0.1 (default: a free one, printed)",
    )
    shell.add_zenoh_config_arg(p, "; given to all three processes, in place of the run's own identity")
    p.add_argument(
        "--zenoh-identity",
        choices=["run", "none"],
        default="run",
        help="run (default): the three processes join Zenoh with credentials made for this run alone, and "
        "the supervisor's access control takes each one's messages from it only, so no other peer can "
        "join (docs/security.md); none: the rig's open loopback defaults (any process on this machine "
        "can join)",
    )
    p.add_argument("--out", type=Path, default=None)
    watchdog_arg(p, f"{CONTROLLER_WAITS}, and the supervisor's {SUPERVISOR_WAITS}")
    spin_arg(p)
    max_late_arg(p)
    p.add_argument(
        "--emulator-rt-priority",
        type=int,
        default=EMULATOR_RT_PRIORITY,
        metavar="P",
        help=f"realtime: the emulator's SCHED_FIFO priority (0: normal; default {EMULATOR_RT_PRIORITY})",
    )
    p.add_argument(
        "--emulator-cpu",
        type=cpu_choice,
        default="auto",
        metavar="N|auto",
        help="realtime: the CPU of the emulator's bus loop, of those allowed (-1: the last, which is "
        "the controller's; auto, the default: the controller's while both loops fit on one CPU, "
        f"up to {SHARED_CPU_DRIVE_RATE:,.0f} drive cycles a second, else the first)",
    )
    attempt_args(p)
    max_torque_arg(p)
    live_args(p)
    p.add_argument("-q", "--quiet", action="store_true")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """The whole rig: emulator, controller and supervisor as three processes (rig.launcher)."""
    from rig import launcher, shell
    from rig.config import load
    from rig.scenario import bus_kind, controllers
    from rig.zenoh_session import config

    # what the children would fail on fails here, before anything starts, in one line
    scenario = load(args.scenario, args.overrides)
    controllers(scenario, [args.controller])
    said = buses_fit(scenario, args.clock)
    if args.zenoh_config is not None:
        config(config_file=args.zenoh_config)
    if args.emulator_cpu == "auto":
        args.emulator_cpu = emulator_cpu(scenario.n, scenario.sim.period, allowed_cpus())
    specs = shell.can_specs(args.can, scenario.bus_layout(), args.rig_id, scenario.joint_names)
    shell.check_can(specs, bus_kind(scenario).fd)
    compile_kernels(scenario)
    hub = f"tcp/127.0.0.1:{args.zenoh_port or shell.free_port()}"
    out = args.out or default_out(scenario.name, args.controller)
    writable(out)
    # its own names, taken before anything starts: a second rig up in the same second (or one
    # that is refused) never opens this one's files
    out, logs = run_files(out, ("emulator", "controller"), numbered=args.out is None)
    identity = None
    if args.zenoh_config is None and args.zenoh_identity == "run":
        from rig.runtime.identity import PROCESSES, RunIdentity

        identity = RunIdentity.create(args.rig_id)
    zenoh = (
        "the run's own identity"
        if identity is not None
        else (f"--zenoh-config {args.zenoh_config}" if args.zenoh_config is not None else "open")
    )
    clock = args.clock
    if clock == Clock.REALTIME:
        shares = args.emulator_cpu in (-1, allowed_cpus() - 1)
        where = "the controller's CPU" if shares else "a CPU of its own"
        clock += f" (the emulator on {where})"
    print(
        f"rig up: CAN {shell.shown(specs)}, Zenoh hub {hub} ({zenoh}), {clock}; logs beside {out}",
        flush=True,
    )
    print("\n".join(said), flush=True)
    try:
        configs = {n: identity.config(n) for n in PROCESSES} if identity is not None else None
        run = launcher.Launch(launcher.commands(args, specs, hub, out, configs), logs, out)
        run.start()
        return run.run()
    finally:
        if identity is not None:
            identity.remove()


def compile_kernels(scenario: Scenario, quiet: bool = False) -> None:
    """The emulator's and the controller's kernels for this arm, loaded (compiled on a first run,
    once: numba caches them) here before the processes start, so that neither waits on the
    other's compilation (a controller waits only seconds for its drives to answer). quiet: not
    a word of a long first compile."""
    import time

    from rig.arm.model import arm_model
    from rig.control.trace import warm_up

    arm = arm_model(scenario)
    t0 = time.monotonic()
    warm_up(arm.kinematics, arm.plant(0.0, False, False))
    took = time.monotonic() - t0
    if took > 5.0 and not quiet:
        print(
            f"rig up: compiled the numerical kernels for {arm.description.name} in {took:.0f} s "
            "(once: later runs load them)",
            flush=True,
        )
