"""Starting and stopping rig processes in tests: bounded in time, loopback only."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: timeouts stretch inside the vcan VM, where software emulation runs ~20x slower
SLOW = 20.0 if os.environ.get("VCANVM") else 1.0
#: the realtime case of a clock parametrisation; skipped in the VM
REALTIME = pytest.param(
    "realtime",
    marks=[
        pytest.mark.skipif(
            bool(os.environ.get("VCANVM")), reason="1 kHz realtime is beyond software emulation"
        ),
        pytest.mark.alone,
    ],
)


def free_port(udp: bool = False) -> int:
    """A loopback port no socket holds now (the system's pick), TCP or UDP: tests running side
    by side (pytest -n) never pick the same one while both use it."""
    kind = socket.SOCK_DGRAM if udp else socket.SOCK_STREAM
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def loopback_spec() -> str:
    """A multicast port of this test's own, so parallel runs never share a bus."""
    return f"loopback:239.74.73.71:{free_port(udp=True)}"


def start(*args: str, new_session: bool = False) -> subprocess.Popen[str]:
    """new_session: a process group of its own, to be signalled as a terminal would (killpg)."""
    return subprocess.Popen(
        [sys.executable, "-m", "rig.cli", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=new_session,
    )


def stop(p: subprocess.Popen[str], sig: int = signal.SIGINT, timeout: float = 10.0) -> tuple[int, str]:
    """Send a signal, wait for the exit; kill (and fail loudly) if it hangs."""
    if p.poll() is None:
        p.send_signal(sig)
    try:
        out, _ = p.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
        raise AssertionError(
            f"process did not stop within {timeout} s after {signal.Signals(sig).name}:\n{out}"
        ) from None
    return p.returncode, out


def kill_left(*ps: subprocess.Popen[str]) -> None:
    """Kill whichever of these is still running (a test's last resort, in `finally`)."""
    for p in ps:
        if p.poll() is None:
            p.kill()
