"""Controller + emulator as separate processes: timing figures. Prints, asserts nothing.

    .venv/bin/python bench/bench_rig.py [--seconds 20] [--busy-poll 0] [-s SCENARIO] [--set F=V]

1. realtime: one trial of --seconds (the scenario's trajectory, repeated; the paper's by
   default) with the controller on SCHED_FIFO if granted; from its iteration summary: period
   error p50/p99/max, cycles late by > 0.5 ms, TPDO-to-RPDO latency, compute time; from the
   emulator: SYNC-to-TPDO latency phase by phase (wake-up, physics, answer, send), and the
   phases' median over the slowest 1 % of SYNCs.
2. lockstep: the same trial as fast as it goes; cycles per second, and the emulator's work
   per SYNC (its answer's phases after the wake-up).

Neither publishes the trial's samples unless --samples (rig up does; a88ceab's figures, issue
23's reference, were measured without).

Each bus of the scenario gets a loopback bus of its own.
Aims: issue 23's (period error p99 <= 1.5 x the canary's, missed TPDOs <= 0.02 %, compute
p50 <= 20 us for the paper's arm), issue 20's for 6 joints (emulator work per SYNC and
controller compute p50 <= 100 us each).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import msgspec
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rig import messages as m  # noqa: E402
from rig.channels import CONTROLLER_ITERATION
from rig.config import Scenario, load, resolve  # noqa: E402
from rig.offline.simulate import initial_state  # noqa: E402
from rig.supervisor.run import configure  # noqa: E402
from rig.zenoh_session import Keys, open_session  # noqa: E402
from tests.procs import start, stop  # noqa: E402
from tests.test_rig_processes import ask, wait_alive  # noqa: E402


def schedstat(pid: int) -> dict[str, tuple[int, int, int]]:
    """Each thread's (name:tid) time on a CPU, time runnable but waiting for one (ns), and
    timeslices, from the kernel's schedstat."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                run, wait, slices = (int(x) for x in f.read().split())
            with open(f"/proc/{pid}/task/{tid}/comm") as f:
                out[f"{f.read().strip()}:{tid}"] = (run, wait, slices)
        except (OSError, ValueError):
            pass
    return out


def busiest(
    before: dict[str, tuple[int, int, int]], after: dict[str, tuple[int, int, int]], cycles: int
) -> str:
    """The thread that ran most between the two readings, per cycle: on a CPU, waiting for one."""
    d = {k: tuple(a - b for a, b in zip(after[k], before[k], strict=True)) for k in after if k in before}
    if not d or not cycles:
        return "-"
    name, (run, wait, slices) = max(d.items(), key=lambda kv: kv[1][0])
    return f"{name} on a CPU {run / cycles / 1e3:.0f} us, runnable waiting {wait / cycles / 1e3:.0f} us, {slices / cycles:.1f} slices per cycle"


def phases(e: m.EmulatorTiming) -> str:
    return ", ".join(f"{p.name} {p.p50:.0f}/{p.p99:.0f}/{p.slowest:.0f}" for p in e.phases)


def incidents(seen: Sequence[m.TimingIncident]) -> str:
    """The incidents by cause: how many, and the longest (a list of every one is unreadable)."""
    by: dict[str, list[float]] = {}
    for i in seen:
        by.setdefault(i.cause, []).append(i.late_ms)
    parts = [f"{c} {len(v)} (longest {max(v):.1f} ms)" for c, v in sorted(by.items())]
    return ", ".join(parts) or "none"


def run(
    clock: str,
    seconds: float,
    busy_poll: float,
    port: int,
    scenario: tuple[Path, list[str]],
    extra: tuple[list[str], list[str]] = ([], []),
) -> tuple[m.IterationSummary, float]:
    path, sets = scenario
    s: Scenario = load(path, sets)
    layout = s.bus_layout()
    cans = [f"loopback:239.74.73.71:{port + 2 + b}" for b in range(layout.count)]
    can = (
        ["--can", cans[0]]
        if layout.count == 1
        else [x for n, c in zip(layout.names, cans, strict=True) for x in ("--can", f"{n}={c}")]
    )
    hub = f"tcp/127.0.0.1:{port + 1}"
    keys = Keys(f"bench{port}")
    given = ["--scenario", str(path), *[x for a in sets for x in ("--set", a)]]
    common = [*given, *can, "--rig-id", keys.rig_id, "--clock", clock, "--busy-poll", str(busy_poll)]
    # (realtime is always run with 0: polling would spin both cores of a 2-core machine)
    emu = start("emulator", *common, "--zenoh-listen", hub, "--truth-every", "10", *extra[0])
    ctl = start("controller", *common, "--zenoh-connect", hub, *extra[1])
    session = open_session(connect=[hub])
    try:
        assert wait_alive(session, keys, {"emulator", "controller"}) == {"emulator", "controller"}
        sums = session.declare_subscriber(keys.of(CONTROLLER_ITERATION), zenoh.handlers.FifoChannel(4))
        ask(
            session,
            keys.controller_cmd,
            msgspec.structs.replace(configure(s), duration=seconds),
            m.ControllerReply,
        )
        x = [float(v) for v in initial_state(s)]
        n = len(x) // 2
        ask(session, keys.emulator_cmd, m.Reset(q=tuple(x[:n]), qd=tuple(x[n:])), m.EmulatorReply)
        ailc = resolve("AILC", s.controllers["AILC"], s)
        kp, kd = ailc.gains(1, s.gains)
        alpha, lp, ld = ailc.learning_gains(1, s.gains)
        stats0 = {"emulator": schedstat(emu.pid), "controller": schedstat(ctl.pid)}
        t0 = time.perf_counter()
        start_it = m.StartIteration(iteration=1, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld)
        ask(session, keys.controller_cmd, start_it, m.ControllerReply)
        summary = msgspec.json.decode(sums.recv().payload.to_bytes(), type=m.IterationSummary)
        wall = time.perf_counter() - t0
        stats1 = {"emulator": schedstat(emu.pid), "controller": schedstat(ctl.pid)}
        for who in stats0:
            print(f"  {who}'s busiest thread: {busiest(stats0[who], stats1[who], summary.timing.cycles)}")
        e = ask(session, keys.emulator_cmd, m.GetStatus(), m.EmulatorReply).status.loop_timing
        print(
            f"  emulator ({e.scheduling}): SYNC-to-TPDO p50 {e.sync_to_tpdo_p50:.0f} us, p99 "
            f"{e.sync_to_tpdo_p99:.0f} us; phases p50/p99/slowest 1 %, us: {phases(e)}; "
            f"late RPDOs {e.late_rpdo} of {e.syncs} SYNCs; incidents {incidents(e.incidents)}"
        )
        sums.undeclare()
        return summary, wall
    finally:
        session.close()
        for p in (ctl, emu):
            code, out = stop(p, signal.SIGINT)
            if code != 0 or "abort" in out:
                print(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--busy-poll", type=float, default=1000.0, help="lockstep: loopback busy-poll window, us")
    ap.add_argument("--emulator-rt-priority", type=int, default=80)
    ap.add_argument(
        "--emulator-cpu",
        type=int,
        default=-1,
        help="realtime: the emulator's CPU (-1: the last, the controller's)",
    )
    ap.add_argument("--spin-us", type=float, default=0.0)
    ap.add_argument("--samples", action="store_true", help="publish the samples (rig up does)")
    ap.add_argument("--no-lockstep", action="store_true")
    ap.add_argument("--no-realtime", action="store_true")
    ap.add_argument(
        "-s", "--scenario", type=Path, default=Path(__file__).parent.parent / "scenarios" / "paper.toml"
    )
    ap.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE", help="as rig up's (repeatable)"
    )
    args = ap.parse_args()
    extra = (
        ["--rt-priority", str(args.emulator_rt_priority), "--cpu", str(args.emulator_cpu)],
        ["--spin-us", str(args.spin_us), *([] if args.samples else ["--no-samples"])],
    )
    port = 30000 + int(time.time()) % 9000 * 2
    if not args.no_realtime:
        realtime(args, port, extra)
    if args.no_lockstep:
        return
    samples = [] if args.samples else ["--no-samples"]
    s, wall = run(
        "lockstep", args.seconds, args.busy_poll, port + 10, (args.scenario, args.set), ([], samples)
    )
    t = s.timing
    print(
        f"lockstep, {'with' if args.samples else 'no'} samples, busy-poll {args.busy_poll:g} us, {t.cycles} cycles in {wall:.2f} s: {t.cycles / wall:,.0f} cycles/s "
        f"({t.cycles / wall * s.timing.cycles / max(1, t.cycles) / 1000:.1f}x real time); "
        f"TPDO-to-RPDO p50 {t.tpdo_to_rpdo_p50:.1f} us; compute p50 {t.compute_p50:.1f} us"
    )


def realtime(args: argparse.Namespace, port: int, extra: tuple[list[str], list[str]]) -> None:
    # busy-polling in realtime would spin both cores of a 2-core machine: lockstep only
    s, wall = run("realtime", args.seconds, 0.0, port, (args.scenario, args.set), extra)
    t = s.timing
    print(f"realtime, {t.cycles} cycles ({args.seconds:g} s), {t.scheduling}, no busy-poll:")
    print(
        f"  period error p50 {t.period_error_p50:.1f} us, p99 {t.period_error_p99:.1f} us, max {t.period_error_max:.0f} us"
    )
    # late_cycles counts each skipped period too: it can exceed the cycles run
    print(f"  late by > 0.5 ms or skipped: {t.late_cycles} periods, against {t.cycles} cycles run")
    print(
        f"  TPDO-to-RPDO p50 {t.tpdo_to_rpdo_p50:.1f} us, p99 {t.tpdo_to_rpdo_p99:.1f} us; "
        f"compute p50 {t.compute_p50:.1f} us, p99 {t.compute_p99:.1f} us; missed TPDO {t.missed_tpdo}"
    )
    print(
        f"  trial aborted: {s.aborted} {s.reason or ''}; max |e| {', '.join(f'{v:.4f}' for v in s.max_e)}; "
        f"canary p99 {t.canary_p99:.0f} us, max {t.canary_max:.0f} us; incidents {incidents(t.incidents)}"
    )


if __name__ == "__main__":
    main()
