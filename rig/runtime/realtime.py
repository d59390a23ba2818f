"""What a 1 kHz loop needs from the machine, written once for the controller and the emulator.

- scheduling: SCHED_FIFO where granted, pinned to one CPU, and every other thread of the
  process (Zenoh's, the publisher) moved off it. On this project's 2-core machines both
  loops share the last CPU and everything else has the first: a loop woken from the other
  CPU waits for an inter-processor interrupt, which a VM turns into an exit to the
  hypervisor (SYNC-to-TPDO p99 155-271 us across CPUs, 114-179 us on one), and a CPU
  that stalls then freezes both loops together, which the drives' windows survive, where
  a stall of the emulator's CPU alone lost TPDOs;
- a canary beside it on the same CPU, one priority higher, so a late cycle can be told
  apart from a late machine (rig.runtime.canary);
- memory locked where permitted (no page fault on the cycle path), the garbage collector's
  start-up objects frozen and collection kept out of trials;
- the CPUs kept out of deep idle states while the loop runs (a PM QoS request of 0 us on
  /dev/cpu_dma_latency, as cyclictest makes): on this project's VMs an idle vCPU halts and
  the hypervisor takes ~20 us more to wake it (a bare Python loop at SCHED_FIFO: wake-up
  p50 44 us without, 23-28 us with; cyclictest 20-24 us);
- deadlines: sleep to an absolute deadline, then spin the last stretch (how long is an
  option: spinning buys lower lateness at the price of the CPU other threads need).
"""

from __future__ import annotations

import ctypes
import functools
import gc
import logging
import math
import os
import resource
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from rig.runtime.canary import Canary

log = logging.getLogger("rig.runtime")
MCL_CURRENT, MCL_FUTURE = 1, 2


def realtime_scheduling(priority: int, cpu: int | None = None) -> tuple[str, int | None]:
    """Ask for SCHED_FIFO for the calling thread and pin it (cpu -1: the last CPU, 0: the
    first). Call it after zenoh.open and after starting helper threads, which would
    otherwise inherit the policy. Returns what was granted (for the logs and summaries)
    and the CPU chosen."""
    parts = []
    # A real-time thread waiting for the GIL held by a helper thread waits up to the
    # switch interval (5 ms by default): more than a control period.
    sys.setswitchinterval(1e-4)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        parts.append(f"SCHED_FIFO {priority}")
    except (PermissionError, OSError, AttributeError) as exc:
        parts.append(f"SCHED_OTHER (SCHED_FIFO refused: {exc})")
    chosen = None
    if cpu is not None:
        try:
            cpus = sorted(os.sched_getaffinity(0))
            chosen = cpus[cpu] if -len(cpus) <= cpu < len(cpus) else cpus[-1]
            os.sched_setaffinity(0, {chosen})
            parts.append(f"on CPU {chosen}")
            if len(cpus) > 1:
                moved = _helpers_off(chosen, set(cpus) - {chosen})
                parts.append(f"({moved} other threads off it)")
        except (OSError, AttributeError) as exc:
            parts.append(f"unpinned ({exc})")
    return " ".join(parts), chosen


#: drive cycles a second (drives times the cycle rate) up to which `rig up` runs the emulator's
#: loop on the controller's CPU. Measured on this project's 2-core VM (docs/realtime.md): the
#: paper's 2 drives at 1 kHz take the two loops 0.66 ms of each 1 ms period on one CPU, a UR5's
#: 6 drives 1.0 ms, so beyond about 3 drives at 1 kHz the loops need a CPU each.
SHARED_CPU_DRIVE_RATE = 3000.0


def emulator_cpu(drives: int, period: float, cpus: int) -> int:
    """The emulator's CPU for `--emulator-cpu auto`, of the CPUs allowed: the controller's (-1,
    the last) while both loops fit on it (SHARED_CPU_DRIVE_RATE), else the first (0), where the
    machine has another."""
    if cpus < 2 or drives / period <= SHARED_CPU_DRIVE_RATE:
        return -1
    return 0


def allowed_cpus() -> int:
    """How many CPUs this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except (OSError, AttributeError):
        return os.cpu_count() or 1


def _helpers_off(cpu: int, others: set[int]) -> int:
    """Move this process's other threads to the other CPUs (threads they start inherit it)."""
    me = threading.get_native_id()
    moved = 0
    for tid in os.listdir("/proc/self/task"):
        if int(tid) != me:
            try:
                os.sched_setaffinity(int(tid), others)
                moved += 1
            except OSError:
                pass  # gone meanwhile
    return moved


def background_priority(nice: int = 15) -> str:
    """Lower this process's CPU share (a logger beside a realtime loop): every thread's nice
    value and, if the process leads its own session (as under `rig up`), its autogroup's,
    which is what the scheduler weighs between sessions. A terminal's session is left alone.
    Returns what was done, for the log."""
    done = []
    try:
        for tid in os.listdir("/proc/self/task"):
            os.setpriority(os.PRIO_PROCESS, int(tid), nice)
        done.append(f"nice {nice}")
    except OSError as exc:
        done.append(f"nice refused ({exc})")
    if os.getsid(0) == os.getpid():
        try:
            with open("/proc/self/autogroup", "w") as f:
                f.write(str(nice))
            done.append("autogroup too")
        except OSError as exc:
            done.append(f"autogroup unchanged ({exc})")
    return ", ".join(done)


def lock_memory() -> str:
    """mlockall(MCL_CURRENT | MCL_FUTURE) where it cannot fail later: as root, or with an
    unlimited RLIMIT_MEMLOCK (a limited one would make later allocations fail instead)."""
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if os.geteuid() != 0 and soft != resource.RLIM_INFINITY:
        return "memory not locked (needs root or an unlimited RLIMIT_MEMLOCK)"
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
            return f"memory not locked ({os.strerror(ctypes.get_errno())})"
    except (OSError, AttributeError) as exc:
        return f"memory not locked ({exc})"
    return "memory locked"


def hold_cpus_awake() -> tuple[int | None, str]:
    """A PM QoS request for 0 us of wake-up latency, held while the returned fd stays open."""
    try:
        fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    except OSError as exc:
        return None, f"CPUs may idle deeply (/dev/cpu_dma_latency: {exc.strerror})"
    try:
        os.write(fd, struct.pack("i", 0))
    except OSError as exc:
        os.close(fd)
        return None, f"CPUs may idle deeply (/dev/cpu_dma_latency: {exc.strerror})"
    return fd, "cpu_dma_latency 0"


def partitioned(values: np.ndarray, kth: list[int]) -> np.ndarray:
    """numpy.partition at kth, always through its generic introselect: with one kth numpy
    selects with x86-simd-sort, which dies of SIGSEGV on the VM suite's emulated CPU (QEMU's
    TCG; seen there in numpy 2.4's argpartition), so the first and last index are always asked
    too, as numpy.percentile asks two."""
    n = len(values)
    return np.partition(values, sorted({0, n - 1, *kth})) if n > 1 else values.copy()


def quantiles_us(values_ns: np.ndarray, *ps: float) -> tuple[float, ...]:
    """The ps-th percentiles of durations in ns, in us (0 for none): numpy.percentile's (its
    linear method, to the bit), from one partial sort. A status is built on a loop's thread
    twice a second, where numpy.percentile's few hundred microseconds per call would hold up
    the drives' answers."""
    n = len(values_ns)
    if not n:
        return (0.0,) * len(ps)
    at = []
    for p in ps:
        h = (n - 1) * (p / 100)
        lo = math.floor(h)
        at.append((lo, min(lo + 1, n - 1), h - lo))
    part = partitioned(values_ns, [i for lo, hi, _ in at for i in (lo, hi)])
    out = []
    for lo, hi, t in at:
        a, b = float(part[lo]), float(part[hi])
        d = b - a
        out.append((a + d * t if t < 0.5 else b - d * (1 - t)) / 1000.0)
    return tuple(out)


@functools.cache
def boot_id() -> str:
    """This boot of this machine: CLOCK_MONOTONIC times compare only within one (read once: a
    status is built on the loop's thread)."""
    try:
        with open("/proc/sys/kernel/random/boot_id") as f:
            return f.read().strip()
    except OSError:
        return ""


class Deadlines:
    """Absolute deadlines every period: sleep to `spin_ns` before the deadline, then spin."""

    def __init__(self, period_ns: int, spin_ns: int = 0) -> None:
        self.period_ns = period_ns
        self.spin_ns = spin_ns
        self.next_ns = time.perf_counter_ns() + period_ns

    def wait(self, idle: Callable[[], object] | None = None) -> int:
        """Until the next deadline; returns it (perf_counter ns). idle: work for the spin, called
        until the deadline (each call short: the deadline is late by the last one's length)."""
        deadline = self.next_ns
        left = deadline - time.perf_counter_ns()
        if left > self.spin_ns:
            time.sleep((left - self.spin_ns) / 1e9)
        if self.spin_ns:
            if idle is None:
                while time.perf_counter_ns() < deadline:
                    pass
            else:
                while time.perf_counter_ns() < deadline:
                    idle()
        return deadline

    def advance(self) -> int:
        """To the next period; returns how many whole periods were overrun and skipped."""
        self.next_ns += self.period_ns
        now = time.perf_counter_ns()
        if now <= self.next_ns + self.period_ns:
            return 0
        skipped = (now - self.next_ns) // self.period_ns
        self.next_ns += skipped * self.period_ns
        return int(skipped)


@dataclass
class Realtime:
    """The realtime set-up of one loop thread, undone by close()."""

    scheduling: str
    cpu: int | None
    canary: Canary | None
    memory: str
    qos_fd: int | None = None

    @classmethod
    def enter(cls, priority: int, cpu: int, canary: bool = True) -> Realtime:
        """Call on the loop's thread, after Zenoh and helper threads are started."""
        memory = lock_memory()
        qos_fd, qos = hold_cpus_awake()
        memory = f"{memory}, {qos}"
        scheduling, chosen = realtime_scheduling(priority, cpu)
        watch = None
        if canary and chosen is not None:
            try:
                watch = Canary(chosen, min(priority + 1, 99))
            except OSError as exc:
                log.warning("no canary on CPU %s: %s", chosen, exc)
        # Start-up made ~10^5 objects (numba, numpy, zenoh): a full collection of them takes
        # 15-45 ms. Frozen, they are never scanned again.
        gc.collect()
        gc.freeze()
        rt = cls(scheduling, chosen, watch, memory, qos_fd)
        log.info("realtime: %s; %s; canary %s", scheduling, memory, "on" if watch else "off")
        return rt

    def close(self) -> None:
        if self.canary is not None:
            self.canary.close()
            self.canary = None
        if self.qos_fd is not None:
            os.close(self.qos_fd)
            self.qos_fd = None
