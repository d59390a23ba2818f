"""`rig up`: the run's three processes, owned by one parent.

- The children run in sessions of their own, so a terminal's Ctrl-C reaches only `rig up`,
  which then stops each of them with exactly one SIGINT (a second one would cut short the
  supervisor finishing the MCAP file). SIGTERM and SIGHUP to `rig up` give the same stop.
- They never outlive it: each is started with PR_SET_PDEATHSIG, so a `rig up` killed
  outright (SIGKILL) sends them SIGTERM, their orderly stop (quick stop, disable, NMT stop,
  the MCAP file finished).
- A child that fails ends the run at once, with its own last error and its log's path.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO

from rig.drive.layout import DEFAULT_BUS
from rig.vocabulary import Clock

PR_SET_PDEATHSIG = 1
#: how long the children get for their orderly stop before they are killed
STOP_WAIT = 5.0
POLL = 0.05
#: a supervisor that failed may have seen a child end before `rig up` did: how long to wait
#: for that child's exit, to name it as the cause
CAUSE_WAIT = 2.0
STOP_ORDER = ("supervisor", "controller", "emulator")
#: realtime: the emulator publishes ground truth every this many SYNCs (100 Hz at 1 kHz): enough to
#: review a run, and the bus loop is spared encoding the rest
REALTIME_TRUTH_EVERY = 10


def die_with(parent: int) -> Callable[[], None]:
    """A preexec_fn: this child gets SIGTERM when `parent` dies (and exits if it already has)."""

    def arm() -> None:
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent:
            os._exit(1)

    return arm


def last_error(log: Path, lines: int = 3) -> str:
    """What a child said last, from its log: its error lines, else its last lines."""
    try:
        text = log.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    errors = [x for x in text if "error" in x.lower() or x.startswith("Traceback")]
    return " | ".join((errors or text)[-lines:]).strip()


class Launch:
    def __init__(self, commands: dict[str, list[str]], logs: dict[str, Path], out: Path) -> None:
        self.commands, self.logs, self.out = commands, logs, out
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._files: list[IO[str]] = []
        self._signal: int | None = None

    def start(self) -> None:
        me = os.getpid()
        for name, cmd in self.commands.items():
            log = self.logs.get(name)
            # "a": the file is this run's, made for it exclusively (rig.cli.common.run_files)
            f = open(log, "a") if log is not None else None  # noqa: SIM115 - closed in close()
            if f is not None:
                self._files.append(f)
            self.procs[name] = subprocess.Popen(
                cmd,
                stdout=f,
                stderr=subprocess.STDOUT if f is not None else None,
                start_new_session=True,
                preexec_fn=die_with(me),
            )

    def run(self) -> int:
        """Until the supervisor ends, a child fails or a signal comes; then stop everything."""
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
            signal.signal(sig, self._on_signal)
        try:
            code = self._watch()
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
                signal.signal(sig, signal.SIG_IGN)  # stopping: another signal must not cut it short
            self.stop()
            self.close()
        return code

    def _on_signal(self, signum: int, _frame: object) -> None:
        self._signal = signum

    def _watch(self) -> int:
        sup = self.procs["supervisor"]
        while True:
            if self._signal is not None:
                print(f"rig up: {signal.Signals(self._signal).name}: stopping", flush=True)
                return 128 + self._signal
            # the others first: they never end on their own in a good run, and one that ended is
            # the cause of whatever the supervisor says next
            if self._child_failed():
                return 1
            code = sup.poll()
            if code is not None:
                if code != 0 and self._child_failed(within=CAUSE_WAIT):
                    return 1  # the supervisor saw a child go and said so first
                if code < 0:
                    name = signal.Signals(-code).name
                    print(
                        f"rig up: the supervisor was killed by {name}; its log {self.out} holds "
                        "what it had written",
                        file=sys.stderr,
                        flush=True,
                    )
                    return 1
                return code
            time.sleep(POLL)

    def _child_failed(self, within: float = 0.0) -> bool:
        """Whether the emulator or the controller has ended (waiting up to `within` s for one
        that is ending); if so, say which, and its last error."""
        deadline = time.monotonic() + within
        while True:
            for name, p in self.procs.items():
                if name != "supervisor" and (c := p.poll()) is not None:
                    said = last_error(self.logs[name]) if name in self.logs else ""
                    print(
                        f"rig up: the {name} exited with {c}"
                        + (f": {said}" if said else "")
                        + (f" (log: {self.logs[name]})" if name in self.logs else ""),
                        file=sys.stderr,
                        flush=True,
                    )
                    return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(POLL)

    def stop(self) -> None:
        """One SIGINT each (supervisor first: it finishes the file), then kill what lingers."""
        for n in STOP_ORDER:
            p = self.procs.get(n)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
        deadline = time.monotonic() + STOP_WAIT
        for n in STOP_ORDER:
            p = self.procs.get(n)
            if p is None:
                continue
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                print(f"rig up: the {n} did not stop within {STOP_WAIT:g} s: killed", file=sys.stderr)
                p.kill()
                p.wait()

    def close(self) -> None:
        for f in self._files:
            f.close()


def can_args(specs: dict[str, str]) -> list[str]:
    """--can as a child takes it: the spec of one default bus as it is, else BUS=SPEC each."""
    if list(specs) == [DEFAULT_BUS]:
        return ["--can", specs[DEFAULT_BUS]]
    return [x for b, spec in specs.items() for x in ("--can", f"{b}={spec}")]


def commands(
    args: argparse.Namespace,
    specs: dict[str, str] | str,
    hub: str,
    out: Path,
    zenoh_configs: dict[str, Path] | None = None,
) -> dict[str, list[str]]:
    """The three command lines of a `rig up`. specs: each bus's transport (one str: the one
    default bus's); zenoh_configs: each process's Zenoh configuration
        file (the run's identity, rig.runtime.identity); else --zenoh-config's for all three."""
    base = [sys.executable, "-m", "rig.cli"]
    shared = ["--scenario", str(args.scenario), *[f"--set={o}" for o in args.overrides]]
    given = args.zenoh_config
    files = zenoh_configs or ({n: given for n in STOP_ORDER} if given is not None else {})

    def zenoh_of(name: str) -> list[str]:
        return ["--zenoh-config", str(files[name])] if name in files else []

    cans = can_args(specs if isinstance(specs, dict) else {DEFAULT_BUS: specs})
    rig = [*cans, "--rig-id", args.rig_id, "--clock", args.clock]
    realtime = args.clock == Clock.REALTIME
    return {
        "supervisor": [
            *base,
            "supervisor",
            *shared,
            "--controller",
            args.controller,
            "--rig-id",
            args.rig_id,
            "--zenoh-listen",
            hub,
            *zenoh_of("supervisor"),
            "--out",
            str(out),
            "--emulator",
            "yes",
            "--attempts",
            str(args.attempts),
            "--watchdog-scale",
            str(args.watchdog_scale),
            *[x for f in args.inject_silence for x in ("--inject-silence", *map(str, f))],
            *(["--live", str(args.live), "--live-host", args.live_host] if args.live is not None else []),
            *(["-q"] if args.quiet else []),
        ],
        "emulator": [
            *base,
            "emulator",
            *shared,
            *rig,
            "--timing",
            args.timing,
            "--zenoh-connect",
            hub,
            *zenoh_of("emulator"),
            *(
                [
                    *("--truth-every", str(REALTIME_TRUTH_EVERY)),
                    *("--rt-priority", str(args.emulator_rt_priority)),
                    *("--cpu", str(args.emulator_cpu)),
                ]
                if realtime
                else []
            ),
        ],
        "controller": [
            *base,
            "controller",
            *shared,
            *rig,
            "--zenoh-connect",
            hub,
            *zenoh_of("controller"),
            "--watchdog-scale",
            str(args.watchdog_scale),
            "--spin-us",
            str(args.spin_us),
            "--max-late",
            str(args.max_late),
            *(["--max-torque", str(args.max_torque)] if args.max_torque is not None else []),
        ],
    }
