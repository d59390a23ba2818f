"""Realtime beside the machine's floor, in one run: prints figures, asserts nothing.

    .venv/bin/python bench/bench_realtime.py [--runs 5] [--cyclictest 30] [-- RIG-UP-ARGS...]

1. cyclictest (Debian's rt-tests: `apt-get install rt-tests`) on both CPUs for --cyclictest
   seconds: the kernel's own wake-up latency at SCHED_FIFO 80, the floor. Skipped, saying
   so, where it is not installed.
2. --runs full `rig up --clock realtime` runs (the paper's scenario unless `-s` says another;
   anything after `--` is passed on, e.g. `-- --set iterations.last=3 --spin-us 50`, or
   `-- -s scenarios/ur5.toml --set 'joints=[{bus="a"},{bus="a"},{bus="b"},...]'`), each
   read back from its MCAP file: every attempt's iteration summary, and the retries with
   their causes. A scenario of one bus runs on a loopback bus of its own unless `--can` is
   given; one of several buses on the rig id's loopback bus for each.
3. cyclictest again: the floor can move during a run of minutes.
4. One `rig up --clock lockstep` run of the same scenario (the same arguments after `--`):
   lockstep equals `rig sim` per sample, so it is the reference realtime is held to.
5. With `--lockstep-against TREE` (a commit, e.g. a88ceab, issue 23's reference): this tree's
   lockstep cycles/s and controller compute p50 beside TREE's, the two rigs alternated round
   by round (bench_alternate.py, --rounds rounds; the paper's scenario, whatever `--` says).

The table: runs completed, retries by cause (machine stall, the rig's own, unattributed),
period error p50 / p99 (median over trials) / max, late cycles (> 0.5 ms) %, missed TPDOs %
(per drive and cycle; also over the trials without any machine stall), late RPDOs % (per drive
and SYNC: torques that acted late, from the emulator), the canary's p99 (the floor measured on
the controller's CPU during the trials) and the ratio p99(rig) / p99(cyclictest); with several
buses, each bus's period error and missed TPDOs.

Then, per iteration, realtime beside lockstep: max |e| and rms e of each task axis (realtime's
the median over the runs of each run's last attempt), their ratio, and |e(0)|, the first
sample's position error (realtime's median and worst over the runs).
"""

from __future__ import annotations

import argparse
import math
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgspec

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from rig import messages as m  # noqa: E402
from rig.config import Scenario, load  # noqa: E402
from rig.supervisor import report  # noqa: E402
from tests.procs import loopback_spec  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_alternate import alternate, ratio  # noqa: E402

PAPER = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"


@dataclass
class Floor:
    p50: list[float]
    p99: list[float]
    max: list[float]
    over_1ms: list[int]


def cyclictest(seconds: int) -> Floor | None:
    """cyclictest on every CPU; per-CPU p50/p99 from its histogram (us), max, wake-ups > 1 ms."""
    exe = shutil.which("cyclictest")
    if exe is None:
        print("cyclictest not found: `apt-get install rt-tests` for the floor; skipping it")
        return None
    out = subprocess.run(
        [
            exe,
            "-m",
            "-p",
            "80",
            "-i",
            "1000",
            "-t",
            "2",
            "-a",
            "0,1",
            "-D",
            str(seconds),
            "-q",
            "-h",
            "20000",
        ],
        capture_output=True,
        text=True,
        check=False,
    ).stdout
    hist: list[list[int]] = []
    for line in out.splitlines():
        if line and line[0].isdigit():
            cols = [int(x) for x in line.split()]
            hist.append(cols[1:])
    if not hist:
        print(f"cyclictest printed no histogram:\n{out}")
        return None
    cpus = len(hist[0])
    maxes = [float(x) for x in re.search(r"# Max Latencies:(.*)", out).group(1).split()]  # type: ignore[union-attr]
    over = [int(x) for x in re.search(r"# Histogram Overflows:(.*)", out).group(1).split()]  # type: ignore[union-attr]
    f = Floor([], [], maxes, [sum(row[c] for row in hist[1000:]) + over[c] for c in range(cpus)])
    for c in range(cpus):
        counts = [row[c] for row in hist]
        total = sum(counts) + over[c]
        for p, dest in ((50, f.p50), (99, f.p99)):
            acc, need = 0, total * p / 100
            for us, n in enumerate(counts):
                acc += n
                if acc >= need:
                    dest.append(float(us))
                    break
            else:
                dest.append(float(len(counts)))
    return f


@dataclass
class Run:
    code: int
    wall: float
    trials: list[m.IterationSummary] = field(default_factory=list)
    late_rpdo: int = 0
    syncs: int = 0
    retries: dict[str, int] = field(default_factory=dict)
    retry_lines: list[str] = field(default_factory=list)
    last_line: str = ""
    #: each iteration's last attempt: its summary, and its first sample's task error
    last: dict[int, m.IterationSummary] = field(default_factory=dict)
    e0: dict[int, tuple[float, ...]] = field(default_factory=dict)


#: the retries line of rig up's output: its causes, in its order
CAUSES = ("machine", "own", "foreign", "unattributed", "start")
RETRIES = re.compile(
    r"retries: \d+ in .*\(machine stall (\d+), the rig's own (\d+), foreign traffic (\d+), "
    r"unattributed (\d+), not an exact start (\d+)\)"
)


def the_scenario(extra: list[str]) -> tuple[Scenario, list[str]]:
    """The scenario rig up will run (its -s and --set among extra), and the arguments that
    give it and its buses: the paper's if extra names none; a loopback bus of the run's own
    for a scenario of one bus if extra gives no --can."""
    ap = argparse.ArgumentParser(add_help=False)
    ap.add_argument("-s", "--scenario", type=Path, default=None)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--can", action="append", default=[])
    known, _ = ap.parse_known_args(extra)
    scenario = load(known.scenario or PAPER, known.set)
    given = [] if known.scenario else ["--scenario", str(PAPER)]
    if not known.can and scenario.bus_layout().count == 1:
        given += ["--can", loopback_spec()]
    return scenario, given


def rig_up(out: Path, port: int, extra: list[str], clock: str = "realtime") -> Run:
    t0 = time.perf_counter()
    _, given = the_scenario(extra)
    p = subprocess.run(
        [
            sys.executable,
            "-m",
            "rig.cli",
            "up",
            *given,
            "--zenoh-port",
            str(port),
            "--rig-id",
            f"rt{port}",
            "--out",
            str(out),
            "--clock",
            clock,
            *extra,
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    run = Run(p.returncode, time.perf_counter() - t0)
    text = p.stdout + p.stderr
    lines = text.splitlines()
    run.last_line = next((x for x in reversed(lines) if "error" in x or "ABORTED" in x), "")
    for line in lines:
        if g := RETRIES.match(line):
            run.retries = dict(zip(CAUSES, map(int, g.groups()), strict=True))
        elif line.startswith("  iteration ") and " -- " in line:
            run.retry_lines.append(line.strip())
    if out.exists():
        from mcap.reader import make_reader

        with open(out, "rb") as f:
            try:
                for _, ch, msg in make_reader(f).iter_messages(topics=["/controller/iteration", "/log"]):
                    if ch.topic == "/controller/iteration":
                        run.trials.append(msgspec.json.decode(msg.data, type=m.IterationSummary))
            except Exception as exc:  # noqa: BLE001 - a damaged file: use what was read
                print(f"  {out}: {exc}")
    # late RPDOs: the live table's last column (the emulator's count for each attempt)
    for line in lines:
        cols = line.split()
        if len(cols) >= 13 and cols[0].isdigit() and cols[1].isdigit() and cols[12].isdigit():
            run.late_rpdo += int(cols[12])
    run.syncs = sum(t.timing.cycles for t in run.trials)
    if out.exists():
        try:
            data = report.read(out)
        except Exception as exc:  # noqa: BLE001 - no run file at all: no per-iteration figures
            print(f"  {out}: {exc}")
        else:
            run.last = dict(data.summaries)
            for i, samples in data.samples.items():
                first = [s for s in samples if s.k == 0]
                if first:
                    run.e0[i] = first[0].e
    return run


def hand(e: tuple[float, ...]) -> float:
    """|e| of the position axes, the first two or three of the paper's (m)."""
    return math.sqrt(sum(v * v for v in e[:3]))


def beside(runs: list[Run], lockstep: Run) -> None:
    """Per iteration: realtime's max |e| and rms e (median over runs) beside lockstep's, and |e(0)|."""
    its = sorted(lockstep.last)
    if not its:
        print("\nlockstep: no iteration completed; nothing to set realtime beside")
        return
    axes = len(lockstep.last[its[0]].max_e)
    print("\nRealtime beside lockstep, per iteration (realtime: median over runs; ratio realtime / lockstep)")
    head = ["iter"]
    for a in range(axes):
        head += [f"max|e{a + 1}| rt", "lockstep", "ratio"]
    for a in range(axes):
        head += [f"rms e{a + 1} rt", "lockstep", "ratio"]
    head += ["|e(0)| rt med / max, um", "lockstep, um", "runs"]
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    all_ratios: list[tuple[int, float]] = []
    for i in its:
        ref = lockstep.last[i]
        done = [r.last[i] for r in runs if i in r.last and not r.last[i].aborted]
        cells = [str(i)]
        for field_name in ("max_e", "rms_e"):
            for a in range(axes):
                want = getattr(ref, field_name)[a]
                got = statistics.median(getattr(t, field_name)[a] for t in done) if done else float("nan")
                if want and done:
                    all_ratios.append((i, got / want))
                cells += [f"{got:.5f}", f"{want:.5f}", f"{got / want:.3f}" if want and done else "-"]
        e0 = [hand(r.e0[i]) * 1e6 for r in runs if i in r.e0 and i in r.last and not r.last[i].aborted]
        rt = f"{statistics.median(e0):.2f} / {max(e0):.2f}" if e0 else "-"
        want0 = f"{hand(lockstep.e0[i]) * 1e6:.2f}" if i in lockstep.e0 else "-"
        cells += [rt, want0, str(len(done))]
        print("| " + " | ".join(cells) + " |")
    if all_ratios:
        outside = sorted({i for i, r in all_ratios if not 0.9 <= r <= 1.1})
        low, high = min(r for _, r in all_ratios), max(r for _, r in all_ratios)
        print(
            f"\nrealtime / lockstep, max |e| and rms e of every axis at every iteration: {low:.3f}-{high:.3f}; "
            + (f"outside 10 % at iteration(s) {outside}" if outside else "within 10 % at every iteration")
        )


def per_bus(trials: list[m.IterationSummary], scenario: Scenario) -> None:
    """Each bus's period error (median over trials of p50 and p99; worst max) and missed TPDOs
    (per drive and cycle), in a rig of several buses."""
    layout = scenario.bus_layout()
    for b, name in enumerate(layout.names):
        mine = [x for t in trials for x in t.timing.buses if x.bus == name]
        if not mine:
            continue
        drives = len(layout.nodes_on(b))
        cycles = sum(t.timing.cycles for t in trials if any(x.bus == name for x in t.timing.buses))
        p50 = statistics.median(x.period_error_p50 for x in mine)
        p99 = statistics.median(x.period_error_p99 for x in mine)
        worst = max(x.period_error_max for x in mine)
        missed = sum(x.missed_tpdo for x in mine)
        print(
            f"| bus {name} ({drives} drives): period error p50 / p99 / max, us; missed TPDOs | "
            f"{p50:.0f} / {p99:.0f} / {worst:.0f}; {pct(missed, drives * cycles)} | |"
        )


def pct(a: float, b: float) -> str:
    return f"{100 * a / b:.3f} %" if b else "-"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument(
        "--cyclictest", type=int, default=30, metavar="S", help="seconds of cyclictest, before and after"
    )
    ap.add_argument("--lockstep-against", metavar="TREE", help="a commit to alternate lockstep with")
    ap.add_argument("--rounds", type=int, default=16, help="rounds of that alternation")
    ap.add_argument("rest", nargs=argparse.REMAINDER, help="-- then arguments for rig up")
    args = ap.parse_args()
    extra = [a for a in args.rest if a != "--"]
    scenario, _ = the_scenario(extra)
    drives = len(scenario.joints)
    print(f"{scenario.name}: {drives} drives on {scenario.bus_layout().count} bus(es)", flush=True)
    before = cyclictest(args.cyclictest)
    runs = []
    with tempfile.TemporaryDirectory(prefix="bench-realtime-") as d:
        for k in range(args.runs):
            port = 30000 + (int(time.time()) + 17 * k) % 9000 * 3
            r = rig_up(Path(d) / f"run{k}.mcap", port, extra)
            runs.append(r)
            done = [t for t in r.trials if not t.aborted]
            p99s = [t.timing.period_error_p99 for t in done]
            print(
                f"run {k + 1}: exit {r.code} in {r.wall:.0f} s, {len(done)} trials completed, "
                f"{len(r.trials) - len(done)} aborted; period error p99 median "
                f"{statistics.median(p99s) if p99s else float('nan'):.0f} us; retries {r.retries or 'none'}"
                + (f"; {r.last_line}" if r.code else ""),
                flush=True,
            )
            for line in r.retry_lines:
                print(f"    {line}")
    after = cyclictest(args.cyclictest)
    with tempfile.TemporaryDirectory(prefix="bench-lockstep-") as d:
        port = 30000 + (int(time.time()) + 17 * args.runs) % 9000 * 3
        lockstep = rig_up(Path(d) / "lockstep.mcap", port, extra, clock="lockstep")
    print(
        f"lockstep: exit {lockstep.code} in {lockstep.wall:.0f} s"
        + (f"; {lockstep.last_line}" if lockstep.code else "")
    )
    here = str(Path(__file__).resolve().parent.parent)
    against = args.lockstep_against
    speed = alternate([against, here], args.rounds, 10.0, lambda _: None) if against else None

    trials = [t for r in runs for t in r.trials if not t.aborted]
    cycles = sum(t.timing.cycles for t in trials)
    quiet = [t for t in trials if not any(i.cause == "machine" for i in t.timing.incidents)]
    retries = {c: sum(r.retries.get(c, 0) for r in runs) for c in CAUSES}
    p50 = statistics.median(t.timing.period_error_p50 for t in trials) if trials else 0.0
    p99 = statistics.median(t.timing.period_error_p99 for t in trials) if trials else 0.0
    p99_spread = [
        statistics.median(t.timing.period_error_p99 for t in r.trials if not t.aborted)
        for r in runs
        if any(not t.aborted for t in r.trials)
    ]
    worst = max((t.timing.period_error_max for t in trials), default=0.0)
    canary = statistics.median(t.timing.canary_p99 for t in trials) if trials else 0.0
    print("\n| figure | rig | floor |")
    print("|---|---|---|")
    print(f"| runs completed (exit 0) | {sum(r.code == 0 for r in runs)} of {len(runs)} | |")
    print(
        f"| retries: machine stall / the rig's own / foreign / unattributed / not an exact start | "
        f"{' / '.join(str(retries[c]) for c in CAUSES)} | |"
    )
    floors = [f for f in (before, after) if f is not None]
    fl = lambda attr: " / ".join(f"{max(getattr(f, attr)):.0f}" for f in floors) or "-"  # noqa: E731
    print(
        f"| period error p50, us (median over trials) | {p50:.0f} | cyclictest {fl('p50')} (before / after) |"
    )
    print(
        f"| period error p99, us (median over trials; per run {', '.join(f'{x:.0f}' for x in p99_spread)}) "
        f"| {p99:.0f} | cyclictest {fl('p99')}; canary on the controller's CPU {canary:.0f} |"
    )
    if canary:
        print(f"| period error p99 / the canary's p99 | {p99 / canary:.2f} | |")
    print(f"| period error max, us | {worst:.0f} | cyclictest {fl('max')} |")
    late = sum(t.timing.late_cycles for t in trials)
    print(f"| late cycles (> 0.5 ms) | {pct(late, cycles)} | |")
    missed = sum(t.timing.missed_tpdo for t in trials)
    outside = missed - sum(t.timing.missed_tpdo_in_stalls for t in trials)
    missed_quiet = sum(t.timing.missed_tpdo for t in quiet)
    cycles_quiet = sum(t.timing.cycles for t in quiet)
    print(
        f"| missed TPDOs (per drive and cycle) | {pct(missed, drives * cycles)}; outside the machine's stalls "
        f"{pct(outside, drives * cycles)}; in the {len(quiet)} trials without a stall over 1 ms "
        f"{pct(missed_quiet, drives * cycles_quiet)} | |"
    )
    rpdo = sum(r.late_rpdo for r in runs)
    print(
        f"| late RPDOs (per drive and SYNC, all attempts) | {pct(rpdo, drives * sum(r.syncs for r in runs))} | |"
    )
    per_bus(trials, scenario)
    if floors:
        ratios = " / ".join(f"{p99 / max(f.p99):.2f}" for f in floors)
        print(f"| ratio p99(rig) / p99(cyclictest, its worse CPU), before / after | {ratios} | |")
        print(
            f"| cyclictest wake-ups later than 1 ms, per CPU | | "
            f"{' / '.join(str(f.over_1ms) for f in floors)} |"
        )
    if speed is not None:
        med, q1, q3, lo, hi = ratio(speed, here, against)
        rate = {t: statistics.median(x[0] for x in v) for t, v in speed.items()}
        compute = {t: statistics.median(x[1] for x in v) for t, v in speed.items()}
        print(
            f"| lockstep cycles/s, this / {against}, per-round median (quartiles; range), "
            f"{args.rounds} rounds | {med:.3f} ({q1:.3f}-{q3:.3f}; {lo:.3f}-{hi:.3f}) | "
            f"{rate[here]:,.0f} against {rate[against]:,.0f} cycles/s |"
        )
        print(
            f"| controller compute p50, us, lockstep (median over rounds) | {compute[here]:.1f} | "
            f"{against}: {compute[against]:.1f} |"
        )
    beside(runs, lockstep)


if __name__ == "__main__":
    main()
