"""Lockstep cycles/s of several trees, a trial of each in turn. Prints, asserts nothing.

    .venv/bin/python bench/bench_alternate.py [--rounds 20] [--seconds 10] TREE [TREE ...]

TREE: a commit (checked out into a temporary worktree, removed after) or a directory; the first
is the reference. The rigs of all the trees are brought up once, side by side, and each is
stopped (SIGSTOP) while another runs its trial: the ratios of a round come from trials seconds
apart. This machine's speed drifts by up to 2x within minutes, so one bench_rig run after
another, each with its own 15 s start-up, gives ratios that scatter from 0.7 to 1.5 for the
same two trees; a round here takes a few seconds.

Each rig is the paper's, lockstep, the loopback bus busy-polled, the samples not published
(issue 23's reference figures of a88ceab were measured so); its drives' heartbeat window is long
enough to stand a stopped master. A tree from before the scenario-driven configuration
(a88ceab) is driven as its own bench_rig did: Configure(duration), the fixed paper gains.
Prints each tree's median, and for each pair the median of the per-round ratios with their
quartiles.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import os
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def drive(port: int, seconds: float) -> None:
    """In a tree's directory: bring its rig up, then one trial per line of standard input,
    printing "cycles/s compute-p50-us aborted" for each."""
    sys.path.insert(0, os.getcwd())
    import msgspec
    import zenoh

    from rig import messages as m
    from rig.config import load
    from rig.offline.simulate import initial_state
    from rig.zenoh_session import Keys, open_session
    from tests.test_rig_processes import ask, wait_alive

    try:
        from rig.supervisor.run import configure
    except ImportError:
        configure = None  # a88ceab's API
    path = Path("scenarios/paper.toml")
    hub = f"tcp/127.0.0.1:{port + 1}"
    keys = Keys(f"alternate{port}")
    common = ["--can", f"loopback:239.74.73.71:{port + 2}", "--rig-id", keys.rig_id, "--clock", "lockstep"]
    common += ["--busy-poll", "1000"]
    if configure is not None:
        common = ["--scenario", str(path), *common]
    log = open(f"/tmp/bench-alternate-{port}.log", "w")  # noqa: SIM115 (the rig's lifetime)
    cli = [sys.executable, "-m", "rig.cli"]
    emu = subprocess.Popen(
        [*cli, "emulator", *common, "--zenoh-listen", hub, "--truth-every", "10"], stdout=log, stderr=log
    )
    session = open_session(connect=[hub])
    procs = [emu]
    try:
        # the emulator up first: in a new worktree it compiles its kernels for minutes, longer
        # than the controller waits for the drives
        assert wait_alive(session, keys, {"emulator"}, 600.0) == {"emulator"}
        ctl = subprocess.Popen(
            [*cli, "controller", *common, "--zenoh-connect", hub, "--no-samples"]
            + ["--consumer-heartbeat-ms", "60000"],
            stdout=log,
            stderr=log,
        )
        procs.insert(0, ctl)
        assert wait_alive(session, keys, {"emulator", "controller"}, 600.0) == {"emulator", "controller"}
        if hasattr(keys, "of"):
            from rig.channels import CONTROLLER_ITERATION

            summaries = keys.of(CONTROLLER_ITERATION)
        else:
            summaries = keys.controller_iteration  # a88ceab's keys
        sums = session.declare_subscriber(summaries, zenoh.handlers.FifoChannel(4))
        s = load(path)
        x = [float(v) for v in initial_state(s)]
        n = len(x) // 2
        if configure is not None:
            from rig.config import resolve

            cfg = msgspec.structs.replace(configure(s), duration=seconds)
            ailc = resolve("AILC", s.controllers["AILC"], s)
            kp, kd = ailc.gains(1, s.gains)
            alpha, lp, ld = ailc.learning_gains(1, s.gains)
        else:
            cfg = m.Configure(duration=seconds)
            kp = kd = lp = ld = (60, 60)
            alpha = 0.75
        ask(session, keys.controller_cmd, cfg, m.ControllerReply)
        print("ready", *(p.pid for p in procs), flush=True)
        for it, _ in enumerate(sys.stdin, 1):
            # stopped for longer than Zenoh's lease (other trees' trials on a slow machine), the
            # session's link to the rig was dropped: a query before it is back gets no reply
            wait_alive(session, keys, {"emulator", "controller"}, 60.0)
            ask(session, keys.emulator_cmd, m.Reset(q=tuple(x[:n]), qd=tuple(x[n:])), m.EmulatorReply)
            start = m.StartIteration(iteration=it, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld)
            t0 = time.perf_counter()
            ask(session, keys.controller_cmd, start, m.ControllerReply)
            summary = msgspec.json.decode(sums.recv().payload.to_bytes(), type=m.IterationSummary)
            wall = time.perf_counter() - t0
            t = summary.timing
            print(f"{t.cycles / wall:.0f} {t.compute_p50:.1f} {int(summary.aborted)}", flush=True)
    finally:
        session.close()
        for p in procs:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()


#: one trial's figures: cycles/s, the controller's compute p50 (us), 1 if it was aborted
Trial = tuple[float, float, int]


def alternate(
    trees: list[str], rounds: int, seconds: float, say: Callable[[str], object] = print
) -> dict[str, list[Trial]]:
    """Each tree's trials, alternated round by round (the order reversed every other round):
    each tree a commit (a temporary worktree, removed after) or a directory. say: where each
    round's line goes."""
    made: list[Path] = []
    rigs: dict[str, tuple[subprocess.Popen[str], list[int]]] = {}
    logs: dict[str, str] = {}
    base = 20000 + int(time.time()) % 400 * 50
    try:
        for i, tree in enumerate(trees):
            where = Path(tree)
            if not where.is_dir():
                where = Path(tempfile.mkdtemp(prefix="bench-alternate-"))
                made.append(where)
                subprocess.run(
                    ["git", "-C", str(ROOT), "worktree", "add", "-q", "--detach", str(where), tree],
                    check=True,
                )
            p = subprocess.Popen(
                [sys.executable, str(Path(__file__).resolve()), "--drive", str(base + 10 * i)]
                + ["--seconds", str(seconds)],
                cwd=where,
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                text=True,
            )
            assert p.stdout is not None
            word, *pids = p.stdout.readline().split() or ["-"]
            if word != "ready":
                raise SystemExit(
                    f"the rig of {tree} did not come up (/tmp/bench-alternate-{base + 10 * i}.log)"
                )
            rigs[tree] = (p, [int(x) for x in pids])
            logs[tree] = f"/tmp/bench-alternate-{base + 10 * i}.log"
            for pid in rigs[tree][1]:
                os.kill(pid, signal.SIGSTOP)
        got: dict[str, list[Trial]] = {t: [] for t in rigs}
        for r in range(rounds):
            order = list(rigs) if r % 2 == 0 else list(rigs)[::-1]
            for tree in order:
                p, pids = rigs[tree]
                assert p.stdin is not None and p.stdout is not None
                for pid in pids:
                    os.kill(pid, signal.SIGCONT)
                time.sleep(0.3)  # its loops back in step before the trial
                p.stdin.write("go\n")
                p.stdin.flush()
                answer = p.stdout.readline().split()
                if len(answer) != 3:
                    raise SystemExit(f"the rig of {tree} stopped answering (its log: {logs[tree]})")
                rate, compute, aborted = answer
                got[tree].append((float(rate), float(compute), int(aborted)))
                for pid in pids:
                    os.kill(pid, signal.SIGSTOP)
            say(f"round {r + 1}: " + ", ".join(f"{t} {got[t][-1][0]:,.0f}" for t in rigs))
        return got
    finally:
        for p, pids in rigs.values():
            for pid in pids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGCONT)
            if p.stdin is not None:
                p.stdin.close()
        for p, _ in rigs.values():
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
        for where in made:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(where)], check=False)
            shutil.rmtree(where, ignore_errors=True)


def ratio(got: dict[str, list[Trial]], tree: str, ref: str) -> tuple[float, float, float, float, float]:
    """tree's cycles/s over ref's, round by round: the median, the quartiles, the lowest and the
    highest."""
    ratios = sorted(a[0] / b[0] for a, b in zip(got[tree], got[ref], strict=True))
    q1, _, q3 = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else (ratios[0],) * 3
    return statistics.median(ratios), q1, q3, ratios[0], ratios[-1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("trees", nargs="*", metavar="TREE")
    ap.add_argument("--rounds", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=10.0, help="each trial's length in rig time")
    ap.add_argument("--drive", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.drive is not None:
        drive(args.drive, args.seconds)
        return
    if not args.trees:
        ap.error("give at least one TREE")
    got = alternate(args.trees, args.rounds, args.seconds, lambda line: print(line, flush=True))
    for tree, runs in got.items():
        rates = [x[0] for x in runs]
        print(
            f"{tree}: median {statistics.median(rates):,.0f} cycles/s ({min(rates):,.0f}-{max(rates):,.0f}); "
            f"compute p50 {statistics.median(x[1] for x in runs):.1f} us; aborted {sum(x[2] for x in runs)}"
        )
    for ref, tree in itertools.combinations(got, 2):
        med, q1, q3, lo, hi = ratio(got, tree, ref)
        print(
            f"{tree} / {ref}: median {med:.3f} (quartiles {q1:.3f}-{q3:.3f}, "
            f"{lo:.3f}-{hi:.3f}, {len(got[tree])} rounds)"
        )


if __name__ == "__main__":
    main()
