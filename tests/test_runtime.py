"""The realtime runtime's pieces: incidents and their attribution (pure), the canary, deadlines."""

import os
import time

import numpy as np
import pytest

from rig.plant_emulator.timing import arrival
from rig.runtime import canary as canaries
from rig.runtime.incidents import (
    FOREIGN,
    LOOKBACK_NS,
    MACHINE,
    OWN,
    UNATTRIBUTED,
    Incident,
    attribute,
    classify,
)
from rig.runtime.realtime import Deadlines, emulator_cpu

MS = 1_000_000


def test_a_late_stretch_is_the_machines_when_its_canary_was_late_over_it_too():
    stalls = [(10 * MS, 9 * MS)]  # the canary woke 9 ms late at t = 10 ms
    assert classify("controller", 11 * MS, 7 * MS, stalls).cause == MACHINE
    assert classify("controller", 30 * MS, 7 * MS, stalls).cause == OWN  # another time
    assert classify("controller", 11 * MS, 30 * MS, stalls).cause == OWN  # far longer than the canary's


def test_attribution_names_the_machine_the_process_or_nobody():
    fault = 200 * MS
    machine = Incident("controller", fault - 20 * MS, 38 * MS, MACHINE)
    emulator = Incident("emulator", fault - 10 * MS, 7 * MS, OWN)
    a = attribute(fault, [machine, emulator], ("controller", "emulator"), to_rig_time=12.5)
    assert a.cause == MACHINE
    assert a.text == "machine stall of 38.0 ms at t = 12.480 s (both processes late)"
    a = attribute(fault, [emulator], ("controller", "emulator"))
    assert (a.cause, a.text) == (OWN, "emulator late by 7.0 ms (controller on time)")
    # the controller late by less, behind the emulator (they share a CPU): said, not hidden
    after_it = Incident("controller", fault - 3 * MS, 1_200_000, OWN)
    a = attribute(fault, [emulator, after_it], ("controller", "emulator"))
    assert (a.cause, a.text) == (OWN, "emulator late by 7.0 ms (controller late by 1.2 ms)")
    old = Incident("emulator", fault - LOOKBACK_NS - 20 * MS, 7 * MS, OWN)
    assert attribute(fault, [old], ("controller", "emulator")).cause == UNATTRIBUTED
    after = Incident("emulator", fault + MS, 7 * MS, OWN)  # after the fault: not its cause
    assert attribute(fault, [after]).cause == UNATTRIBUTED


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux only")
@pytest.mark.alone
def test_the_canary_wakes_every_period_and_records_its_lateness():
    c = canaries.Canary(cpu=sorted(os.sched_getaffinity(0))[-1], priority=1, period_ns=1_000_000)
    try:
        deadline = time.monotonic() + 10
        while c.wakeups() < 200 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert c.running
        n = c.wakeups()
        hist = c.histogram()
        assert n >= 200 and n - 5 <= sum(hist) <= n + 5  # read while it runs
        stalls, count = c.stalls()
        assert all(s.late_ns > canaries.EVENT_NS for s in stalls)
        assert c.stalls(count)[0] == []  # nothing new since
        assert 0 < canaries.percentile_us(hist, 50) <= canaries.percentile_us(hist, 99)
        path = c.path
    finally:
        c.close()
    assert not path.exists() and not c.running


def test_the_canary_dies_with_its_parent():
    """It is the loop's witness: it must never outlive the process it watches."""
    import subprocess
    import sys

    code = (
        "import os, sys, time; from rig.runtime.canary import Canary;"
        "c = Canary(0, 1); time.sleep(0.3); print(c._proc.pid, c.path, flush=True); os._exit(0)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30)
    pid, path = int(out.stdout.split()[0]), out.stdout.split()[1]
    assert not os.path.exists(path)  # no name left behind, whatever happens to the parent
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.05)
    else:
        os.kill(pid, 9)
        raise AssertionError("the canary outlived its parent")


def test_deadlines_never_drift_and_skip_whole_overruns_visibly(monkeypatch):
    """On a clock of the test's own (the machine's would make it a timed test)."""
    import rig.runtime.realtime as rt

    now = [10_000_000]

    def sleep(s):
        now[0] += round(s * 1e9) + 20_000  # a wake-up late by 20 us, as from sleep

    monkeypatch.setattr(rt.time, "perf_counter_ns", lambda: now[0])
    monkeypatch.setattr(rt.time, "sleep", sleep)
    d = Deadlines(1_000_000)
    first = d.wait()
    assert first == 11_000_000 and now[0] >= first
    assert d.advance() == 0 and d.next_ns == first + 1_000_000
    now[0] += 5_500_000  # a cycle overran: now 16.52 ms, the next deadline was 13 ms
    skipped = d.advance()
    assert skipped == 3 and d.next_ns == 16_000_000  # 13, 14 and 15 skipped; 16 already due
    assert (d.next_ns - first) % 1_000_000 == 0 and now[0] - 1_000_000 < d.next_ns <= now[0] + 1_000_000


def test_the_spin_before_a_deadline_does_the_idle_work_and_ends_at_the_deadline(monkeypatch):
    """The controller drains the bus in the spin, not after the deadline: the idle work runs
    from the wake-up until the deadline (each call moving the test's clock on 3 us), and the
    wait returns the deadline itself."""
    import rig.runtime.realtime as rt

    now = [0]
    calls = []

    def sleep(s):
        now[0] += round(s * 1e9) + 20_000  # woken 20 us late: 80 us of the 100 us spin left

    def idle():
        calls.append(now[0])
        now[0] += 3_000

    monkeypatch.setattr(rt.time, "perf_counter_ns", lambda: now[0])
    monkeypatch.setattr(rt.time, "sleep", sleep)
    d = Deadlines(1_000_000, spin_ns=100_000)
    assert d.wait(idle) == 1_000_000
    assert calls[0] == 920_000 and len(calls) == 27 and now[0] >= 1_000_000 > calls[-1]
    d.advance()
    without = Deadlines(1_000_000, spin_ns=0)  # no spin: no idle work either
    without.next_ns = now[0] + 1_000_000
    calls.clear()
    without.wait(idle)
    assert calls == []


def test_a_trials_missed_tpdos_are_split_into_the_machines_and_the_rest():
    from rig.controller.process import TrialTiming

    class FakeCanary:
        def histogram(self):
            return [0] * canaries.HIST_BINS

        def stretches(self, since=0):
            return [(100 * MS, 3 * MS)]  # the machine late from 100 to 103 ms

    tm = TrialTiming(10)
    tm.record(0, 1, 1, 2, 101 * MS)  # inside the stall
    tm.record(0, 1, 1, 1, 150 * MS)  # far from it
    tm.record(0, 1, 1, 0, 160 * MS)
    s = tm.stats("test", FakeCanary(), ([0] * canaries.HIST_BINS, 0))
    assert (s.missed_tpdo, s.missed_tpdo_in_stalls, s.cycles) == (3, 2, 3)


def test_the_longest_stretch_near_a_fault_is_its_cause():
    fault = 200 * MS
    hiccup = Incident("emulator", fault - 60 * MS, 3 * MS, MACHINE)
    stopped = Incident("emulator", fault - 55 * MS, 50 * MS, OWN)
    a = attribute(fault, [hiccup, stopped], ("controller", "emulator"))
    assert (a.cause, a.text) == (OWN, "emulator late by 50.0 ms (controller on time)")


def test_the_emulators_loop_timing_is_a_trials_from_its_reset():
    from rig.plant_emulator.timing import LoopTiming

    t = LoopTiming()
    t.sync(received=10.0, in_hand=10.0001, answered=10.0003)  # before the reset: not the trial's
    t.stretch(5 * MS, 30 * MS)  # ended 200 ms before it: not the trial's either
    t.stretch(100 * MS, 140 * MS)  # ended 5 ms before it, though it began 145 ms before: its
    t.reset(syncs=100, canary=None, now_ns=245 * MS)
    for k in range(4):
        t.sync(received=20.0 + k / 1000, in_hand=20.00005 + k / 1000, answered=20.0002 + k / 1000)
    t.stretch(7 * MS, MS // 2)  # under a millisecond: no incident
    t.stretch(9 * MS, 3 * MS)
    s = t.summary(syncs=104, late_rpdo=1, scheduling="normal", canary=None)
    assert s.syncs == 4 and s.late_rpdo == 1
    assert abs(s.sync_to_tpdo_p50 - 200) < 1 and abs(s.sync_wake_p99 - 50) < 1
    assert [(i.who, i.at_ns, i.late_ms, i.cause) for i in s.incidents] == [
        ("emulator", 100 * MS, 140.0, OWN),
        ("emulator", 9 * MS, 3.0, OWN),
    ]


def test_the_emulators_slowest_syncs_are_shown_phase_by_phase():
    """Issue 23: which phase makes a late answer late. 199 SYNCs answered in 100 us with 10 us of
    physics, and 2 answered in 900 us whose physics took 800: the slowest 1 % (2 of 201) show
    physics as the cause, while its p50 stays the usual one."""
    from rig.plant_emulator.timing import LoopTiming

    t = LoopTiming()
    us = 1000
    for k in range(201):
        slow = k in (50, 150)
        physics = (800 if slow else 10) * us
        t.sync(1.0 + k, 1.0 + k + 20e-6, 1.0 + k + (900e-6 if slow else 100e-6), (physics, 50 * us, 20 * us))
    s = t.summary(syncs=201, late_rpdo=0, scheduling="normal", canary=None)
    by = {p.name: p for p in s.phases}
    assert list(by) == ["wake", "physics", "answer", "send"]
    assert by["physics"].p50 == pytest.approx(10) and by["physics"].slowest == pytest.approx(800)
    assert by["answer"].slowest == pytest.approx(50) and by["wake"].slowest == pytest.approx(20, abs=0.01)


def test_what_the_aborted_trial_counted_itself_comes_before_incidents_seen_elsewhere():
    """Issue 24: the controller SIGSTOPped for 300 ms (its trial counted 302 late cycles); the
    emulator's loop, its SYNCs gone, also shows a long stretch, longer still. The retry was blamed
    on the emulator in 3 of 8 runs: the longest stretch won. Now the trial's own count names the
    controller."""
    fault = 900 * MS
    controller = Incident("controller", fault - 320 * MS, 300 * MS, OWN)
    emulator = Incident("emulator", fault - 330 * MS, 310 * MS, OWN)
    before = attribute(fault, [controller, emulator], ("controller", "emulator"))
    assert before.text.startswith("emulator late by 310.0 ms")  # the old reading, without the count
    a = attribute(fault, [controller, emulator], ("controller", "emulator"), counted={"controller": 302})
    assert (a.cause, a.text) == (
        OWN,
        "controller late by 300.0 ms, 302 late cycles in the trial (emulator late by 310.0 ms)",
    )
    # a count and no incident near the fault: the count says who
    a = attribute(fault, [], ("controller", "emulator"), counted={"controller": 51})
    assert (a.cause, a.text) == (
        OWN,
        "controller late in 51 cycles of the trial (its own count; no incident beside it)",
    )
    # no late cycle counted: the incidents decide, as before
    assert (
        attribute(fault, [controller, emulator], ("controller", "emulator"), counted={"controller": 0})
        == before
    )


def test_a_process_late_a_millisecond_at_a_time_does_not_explain_a_long_stretch_beside_it():
    """CI at 869b8e9: the emulator SIGSTOPped for 50 ms in a realtime trial whose controller was
    late by about a millisecond in 704 cycles. Its count named the controller ("controller late by
    1.1 ms ... (emulator late by 63.3 ms)"), and the stall the test made went unnamed. A count
    names its process only beside a stretch of its own about as long as the longest."""
    fault = 1_500 * MS
    controller = [Incident("controller", fault - k * 7 * MS, 1_100_000, OWN) for k in range(1, 12)]
    emulator = Incident("emulator", fault - 70 * MS, 63_300_000, OWN)
    a = attribute(fault, [*controller, emulator], ("controller", "emulator"), counted={"controller": 704})
    assert (a.cause, a.text) == (OWN, "emulator late by 63.3 ms (controller late by 1.1 ms)")
    # the controller standing still about as long as the emulator's stretch is named
    stopped = Incident("controller", fault - 70 * MS, 40 * MS, OWN)
    a = attribute(
        fault, [*controller, stopped, emulator], ("controller", "emulator"), counted={"controller": 704}
    )
    assert a.text == "controller late by 40.0 ms, 704 late cycles in the trial (emulator late by 63.3 ms)"


def test_foreign_traffic_beside_a_fault_is_named_as_its_cause():
    """Issue 24: 5-15k frames/s of COB-IDs the rig ignores, in realtime: the stops were named the
    rig's own lateness or a machine stall, never the traffic. The bus watch counts those frames;
    beside a fault, a frame a period or more is named."""
    from rig.drive import pdo, sync
    from rig.drive.buswatch import BusWatch
    from rig.drive.frame import Frame

    watch = BusWatch((1, 2))
    for f in (Frame(0x123, b"\x00" * 8), Frame(0x7E5, b""), Frame(0x18A, b"\x01"), Frame(0x703, b"\x05")):
        watch.frame(f)  # unknown COB-IDs, another node's TPDO; a stranger's heartbeat is a violation instead
    for f in (pdo.encode_tpdo1(1, 0x27, 0, 0), sync.encode(1)):
        watch.frame(f)  # the rig's own, or a violation: not foreign
    assert watch.foreign == 3
    fault = 900 * MS
    late = Incident("controller", fault - 20 * MS, 8 * MS, OWN)
    a = attribute(fault, [late], ("controller",), counted={"controller": 40}, foreign_per_period=9.5)
    assert a.cause == FOREIGN
    assert a.text == (
        "foreign traffic on the bus: 9.5 frames a period of COB-IDs the rig does not use beside it "
        "(controller late by 8.0 ms, 40 late cycles in the trial)"
    )
    assert attribute(fault, [late], ("controller",), foreign_per_period=0.2).cause == OWN  # a trickle is not


def test_the_loops_percentiles_are_numpys_to_the_bit():
    """The loops' statuses take percentiles from one partial sort (numpy.percentile costs a few
    hundred microseconds a call on a loop's thread); they must be numpy's own numbers."""
    from rig.runtime.realtime import quantiles_us

    rng = np.random.default_rng(23)
    for n in (1, 2, 3, 100, 2001):
        for _ in range(40):
            a = rng.integers(-(10**7), 10**9, n).astype(np.int64)
            ps = (50.0, 99.0, 0.0, 100.0, float(rng.uniform(0, 100)))
            assert quantiles_us(a, *ps) == tuple(float(np.percentile(a, p)) / 1000.0 for p in ps)
    assert quantiles_us(np.zeros(0, dtype=np.int64), 50, 99) == (0.0, 0.0)


def test_the_emulators_periodic_status_summarises_its_newest_syncs_and_a_query_all_of_them():
    """The periodic status is built on the bus loop: its percentiles are over the newest
    STATUS_WINDOW SYNCs (a bounded cost in a long trial), across the ring's wrap; a GetStatus
    summarises every SYNC kept. Both are numpy's numbers for those SYNCs."""
    from rig.plant_emulator.timing import LATENCY_RING, STATUS_WINDOW, LoopTiming

    timing = LoopTiming()
    count = LATENCY_RING + 3 * STATUS_WINDOW // 2  # the newest window spans the ring's wrap
    latency_us = (np.arange(count) * 7919) % 1000 + 1.0  # a different spread in every window
    for i, us in enumerate(latency_us):
        timing.sync(1.0, 1.0 + us * 0.25e-6, 1.0 + us * 1e-6, (i % 5, i % 11, int(us)))
    newest = timing.summary(count, 0, "normal", None, STATUS_WINDOW)
    every = timing.summary(count, 0, "normal", None)
    assert (newest.over, every.over) == (STATUS_WINDOW, LATENCY_RING)
    for got, kept in ((newest, latency_us[-STATUS_WINDOW:]), (every, latency_us[-LATENCY_RING:])):
        ns = np.round(kept * 1e3).astype(np.int64)
        assert got.sync_to_tpdo_p99 == float(np.percentile(ns, 99)) / 1000.0
        send = got.phases[3]
        assert send.name == "send" and send.p50 == float(np.percentile(kept.astype(np.int64), 50)) / 1000.0
    assert newest.sync_to_tpdo_p99 != every.sync_to_tpdo_p99


def test_telemetry_written_before_any_subscriber_is_known_is_delivered_whole_and_in_order():
    """The VM suite at 1f3c34e: under software emulation the telemetry publisher process came up
    after the controller's first trial had begun, put the samples waiting in its pipe before its
    session knew of the supervisor's subscriber, and Zenoh dropped them at the source; the
    supervisor then saw sample 58 first and stopped the run. Nothing written is put into the void."""
    import queue

    from rig.runtime.telemetry import Telemetry
    from rig.zenoh_session import open_session
    from tests.procs import free_port

    hub = f"tcp/127.0.0.1:{free_port()}"
    key = "rig/telemetry-test/controller/sample"
    session = open_session([hub], [])
    t = Telemetry([key], [hub])
    try:
        for i in range(50):
            assert t.put(key, str(i).encode())
        time.sleep(1.0)  # the publisher process starts, and would have put them by now
        got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
        session.declare_subscriber(key, lambda s: got.put(s.payload.to_bytes()))
        assert t.put(key, b"50")
        assert [got.get(timeout=20) for _ in range(51)] == [str(i).encode() for i in range(51)]
    finally:
        t.close()
        session.close()


def test_per_cycle_telemetry_is_held_a_little_and_written_whole_with_everything_else():
    """A per-cycle stream's messages go into the pipe a few kilobytes at a time (a write per
    cycle cost the loop a system call each); another message goes at once, after them; what is
    held when the loop closes is written then. Every message arrives, each key's in order."""
    import queue

    from rig.runtime.telemetry import PIPE_BUF, Telemetry
    from rig.zenoh_session import open_session
    from tests.procs import free_port

    hub = f"tcp/127.0.0.1:{free_port()}"
    sample, event = "rig/batch-test/controller/sample", "rig/batch-test/controller/event"
    session = open_session([hub], [])
    got: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    session.declare_subscriber(
        "rig/batch-test/**", lambda s: got.put((str(s.key_expr), s.payload.to_bytes()))
    )
    t = Telemetry([sample, event], [hub])
    try:
        for i in range(3):
            assert t.put(sample, b"s%d" % i, batch=True)
        assert t.sent == 0  # held
        assert t.put(event, b"e0")
        assert t.sent == 4  # the held ones first, then the event
        big = [b"x" * 300 + b"%d" % i for i in range(40)]  # more than PIPE_BUF in all
        for b in big:
            t.put(sample, b, batch=True)
        assert PIPE_BUF < 40 * 300 and 4 < t.sent < 44
    finally:
        t.close()
    assert t.sent == 44 and t.dropped == 0
    arrived = [got.get(timeout=20) for _ in range(44)]
    assert [p for k, p in arrived if k == sample] == [b"s0", b"s1", b"s2", *big]
    assert [p for k, p in arrived if k == event] == [b"e0"]
    session.close()


def test_the_emulator_shares_the_controllers_cpu_only_while_both_loops_fit_on_it():
    """--emulator-cpu auto: the controller's CPU (-1) up to 3,000 drive cycles a second, the
    first CPU (0) beyond, and the one CPU there is on a machine of one."""
    assert emulator_cpu(2, 0.001, 2) == -1  # the paper
    assert emulator_cpu(3, 0.001, 2) == -1
    assert emulator_cpu(3, 0.002, 2) == -1  # the PUMA's three on one bus at 500 Hz
    assert emulator_cpu(6, 0.004, 2) == -1  # the UR5 on one bus at 250 Hz
    assert emulator_cpu(6, 0.001, 2) == 0  # the UR5 at 1 kHz, on three buses or FD
    assert emulator_cpu(4, 0.001, 2) == 0
    assert emulator_cpu(6, 0.001, 1) == -1


def test_a_frame_is_taken_at_its_arrival_by_a_plausible_receive_timestamp():
    """The emulator acts on a frame when it reached the socket, not when its loop got to it;
    a stamp from another clock, or from after it was in hand, gives the time in hand; and the
    plant's time never runs back."""
    wall, now = 1_700_000_000.000500, 100.000500
    # a wall-clock double resolves 0.24 us today: the age is good to that
    assert arrival(wall - 0.000300, wall, now, 0.0) == pytest.approx(100.000200, abs=1e-6)
    assert arrival(wall + 0.001, wall, now, 0.0) == now  # stamped after it was in hand
    assert arrival(12.5, wall, now, 0.0) == now  # a device's own epoch
    assert arrival(None, wall, now, 0.0) == now  # no stamp (a bus without one)
    assert arrival(wall - 1.0, wall, now, 0.0) == now  # beyond MAX_AGE: not this clock
    assert arrival(wall - 0.000300, wall, now, 100.000400) == 100.000400  # after the last frame's


def test_a_recent_count_is_the_growth_over_the_last_cycles_of_its_window():
    """A burst of foreign frames beside a fault, which a whole trial's average would hide."""
    from rig.controller.timing import RecentCount

    r = RecentCount(window=10)
    assert r.over(0) == (0, 0)
    for c in range(30):
        r.cycle(0 if c < 25 else 40 * (c - 24))  # 40 frames a cycle from cycle 25
    assert r.over(200) == (200, 10)  # the last 10 cycles: all of the burst
