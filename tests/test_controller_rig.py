"""The controller against the emulator (one process, virtual bus, lockstep)."""

import contextlib
import itertools
import math
import time

import msgspec
import numpy as np
import pytest
from msgspec.structs import replace

from rig import messages as m
from rig.controller.bringup import configure_pdos
from rig.controller.core import HoldGains, Supervision
from rig.controller.options import ControllerOptions
from rig.controller.process import ControllerProcess
from rig.drive import pdo
from rig.drive.master import DriveError
from rig.drive.transport import open_bus, to_message
from rig.plant_emulator.options import EmulatorOptions
from rig.plant_emulator.process import EmulatorProcess
from rig.vocabulary import Mode, Timing
from tests.rig_helpers import OneProcessRig, lockstep_equals_sim, mirrored

_buses = itertools.count()


@pytest.mark.parametrize("timing,delay", [(Timing.CIA402, 1), (Timing.IDEAL, 0)])
def test_first_iterations_equal_the_offline_simulator(paper, timing, delay):
    lockstep_equals_sim(paper, 2, timing, delay)


@pytest.fixture
def rig(paper):
    # tests that drop frames: short waits, and the realtime tolerance of a few missing TPDOs
    r = OneProcessRig(mirrored(paper, 3), tpdo_timeout=0.05, exact=False)
    yield r
    r.close()


def start(r, i=1, kp=(60.0, 60.0)):
    return r.controller.command(m.StartIteration(iteration=i, kp=kp, kd=kp, alpha=0.75, lp=kp, ld=kp))


def run_until_idle(r, limit=5000):
    c = r.controller
    for _ in range(limit):
        if not c.step_lockstep():
            break
    return c.summaries[-1]


def test_command_validation_names_the_problem(rig):
    c = rig.controller
    cases = [
        (b"{", "JSON"),
        (b'{"cmd": "warp"}', "warp"),
        (
            b'{"cmd": "start", "iteration": 1, "kp": [-1, 2], "kd": [1, 1], "alpha": 1, "lp": [1, 1], "ld": [1, 1]}',
            "kp",
        ),
        (b'{"cmd": "start", "iteration": 1}', "kp"),
        (b'{"cmd": "configure", "duration": 0.0005}', "whole number"),
        (b'{"cmd": "configure", "duration": -1}', "duration"),
        (b'{"cmd": "move", "q": [1, 2, 3]}', "q"),
        (
            b'{"cmd": "start", "iteration": 1, "kp": [1, 1], "kd": [1, 1], "alpha": 1, "lp": [1, 1], "ld": [1, 1], "extra": 1}',
            "extra",
        ),
    ]
    for payload, needle in cases:
        r = c.command(payload)
        assert not r.ok and needle in r.error, (payload, r.error)
    assert c.core.mode == Mode.HOLD  # nothing happened
    assert start(rig).ok
    r = c.command(m.encode(m.MoveTo(q=(0.0, 0.0))))
    assert not r.ok and "trial" in r.error
    r = c.command(m.encode(m.ResetMemory()))
    assert not r.ok and "during a trial" in r.error
    assert not start(rig).ok  # one trial at a time
    assert c.command(m.encode(m.Abort(reason="test"))).ok
    assert c.summaries[-1].aborted and c.summaries[-1].reason == "test"


def test_start_before_configure_is_refused(paper):
    with emulator_and_controller(paper) as (_, c):
        c.bring_up()
        r = c.command(m.StartIteration(iteration=0, kp=(1, 1), kd=(1, 1), alpha=1, lp=(1, 1), ld=(1, 1)))
        assert not r.ok and "configure" in r.error


@pytest.mark.parametrize(
    "fault,needle",
    [
        (m.InjectFaults(drop_fraction=1.0), "no TPDO for 6 cycles"),
        (m.InjectFaults(silent=True), "no TPDO"),
    ],
)
def test_quick_stop_when_tpdos_stop(rig, fault, needle):
    assert start(rig).ok
    for _ in range(100):
        rig.controller.step_lockstep()
    assert rig.emulator.request(m.encode(fault)).ok
    s = run_until_idle(rig)
    assert s.aborted and needle in s.reason and 100 < s.samples < 120
    assert rig.controller.core.mode == Mode.STOPPED
    assert any("abort" in e.text for e in rig.controller.events)


def test_a_single_lost_frame_is_counted_not_fatal(rig):
    assert rig.emulator.request(m.encode(m.InjectFaults(drop_fraction=0.02, seed=3))).ok
    assert start(rig).ok
    s = run_until_idle(rig)
    assert not s.aborted and s.samples == 2001
    assert s.timing.missed_tpdo > 20


def test_a_late_stretch_that_ended_just_before_a_trial_is_among_the_incidents_of_its_fault(rig):
    """The controller stood still for 300 ms in the hold just before a trial (stopped, or the
    machine stalled), and the trial stops at once: that stretch is among the trial's incidents
    by when it ended, though it began long before (the attribution looks back from the fault,
    rig.runtime.incidents). One that ended long before is not the trial's."""
    c = rig.controller
    now = time.perf_counter_ns()
    stood = (now - 310_000_000, 300_000_000)  # ended 10 ms ago
    c._recent_late.extend([(now - 2_000_000_000, 5_000_000), stood])
    assert start(rig).ok
    assert rig.emulator.request(m.encode(m.InjectFaults(drop_fraction=1.0))).ok
    s = run_until_idle(rig)
    assert s.aborted
    assert [(i.who, i.at_ns, i.late_ms) for i in s.timing.incidents] == [("controller", stood[0], 300.0)]


def test_quick_stop_on_drive_fault_emcy(rig):
    """A joint-speed fault in the drive: EMCY 0x8400 and a fault statusword."""
    for d in rig.emulator.core.drives:
        d.od[0x2000] = 1000  # 1000 increments/s: any motion is over the limit
    assert start(rig).ok
    s = run_until_idle(rig)
    assert s.aborted and "EMCY 0x8400" in s.reason
    assert s.fault == "drive"


def test_each_abort_names_its_kind_of_fault(rig):
    """What the supervisor retries (timing, drive) and what it does not (divergence, command)."""
    assert start(rig).ok
    assert rig.emulator.request(m.encode(m.InjectFaults(drop_fraction=1.0))).ok
    timing = run_until_idle(rig)
    assert rig.emulator.request(m.encode(m.InjectFaults())).ok
    assert rig.controller.command(m.encode(m.Enable())).ok
    run_until_idle(rig)
    assert start(rig, i=2, kp=(5000.0, 5000.0)).ok
    diverged = run_until_idle(rig)
    assert rig.controller.command(m.encode(m.Enable())).ok
    run_until_idle(rig)
    assert start(rig, i=3).ok
    assert rig.controller.command(m.encode(m.Abort(reason="by hand"))).ok
    by_hand = rig.controller.summaries[-1]
    assert [(x.aborted, x.fault) for x in (timing, diverged, by_hand)] == [
        (True, "timing"),
        (True, "divergence"),
        (True, "command"),
    ]
    assert all(x.fault_ns > 0 for x in (timing, diverged, by_hand))
    assert rig.controller.status().fault == "command"


def test_enabling_rides_out_a_silent_drive_and_resets_its_fault(rig):
    """Enabling after a fault: missing TPDOs and the drive's fault are what it resets, not reasons
    to stop; it gives up only after its cycle budget."""
    rig.emulator.core.drives[0].raise_fault(0x8250, "test: sync lost")
    assert rig.controller.command(m.encode(m.Abort(reason="test"))).ok
    assert rig.emulator.request(m.encode(m.InjectFaults(silence_at=0, silence_syncs=30))).ok
    rig.emulator.core.k = 0
    assert rig.controller.command(m.encode(m.Enable())).ok
    for _ in range(200):
        rig.controller.step_lockstep()
    assert rig.controller.core.mode == Mode.HOLD
    assert rig.emulator.core.drives[0].fault_reason is None


def test_enabling_gives_up_after_its_budget(paper):
    with emulator_and_controller(paper, tpdo_timeout=0.001) as (emu, c):
        c.bring_up()
        # the budget only now: a loaded host may take more than 20 of these 1 ms cycles to bring
        # the drives up (their TPDOs late), which is not what this tests
        c.core.supervision = Supervision(enable_cycles=20)
        emu.request(m.encode(m.InjectFaults(silent=True)))
        assert c.command(m.encode(m.Abort(reason="test"))).ok
        assert c.command(m.encode(m.Enable())).ok
        for _ in range(100):
            c.step_lockstep()
        assert c.core.mode == Mode.STOPPED
        assert "did not reach operation enabled in 20 cycles" in c.core.abort_reason


def test_every_emcy_is_counted_and_logged_warnings_too(rig):
    """The torque limit (0x8311) is a warning: the trial goes on, but it is on record (and the
    lowered limit, a setting changed behind the rig's back, stops the next start)."""
    assert start(rig).ok
    for d in rig.emulator.core.drives:
        d.od[0x6072] = 5  # 0.5 % of rated torque: every command saturates
    s = run_until_idle(rig)
    assert not s.aborted or "0x8311" not in (s.reason or "")
    assert rig.controller.core.emcy_counts.get((0, 0x8311), 0) >= 1
    assert any("EMCY 0x8311" in e.text and e.level == "warning" for e in rig.controller.events)


def test_quick_stop_on_divergence(rig):
    assert start(rig, kp=(5000.0, 5000.0)).ok  # far beyond the 1 kHz stability limit
    s = run_until_idle(rig)
    assert s.aborted and "diverging" in s.reason
    assert math.isfinite(s.max_e[0])


def test_enable_recovers_after_an_abort(rig):
    assert start(rig).ok
    rig.controller.command(m.encode(m.Abort()))
    assert rig.controller.core.mode == Mode.STOPPED
    assert rig.controller.command(m.encode(m.Enable())).ok
    for _ in range(50):
        rig.controller.step_lockstep()
    assert rig.controller.core.mode == Mode.HOLD
    assert start(rig).ok


def test_move_to_settles(rig):
    target = (0.1, 1.2)
    assert rig.controller.command(m.encode(m.MoveTo(q=target))).ok
    for _ in range(20000):
        if not rig.controller.step_lockstep():
            break
    st = rig.controller.status()
    assert st.settled and st.q == pytest.approx(target, abs=2e-3)


@contextlib.contextmanager
def emulator_and_controller(paper, tweak=lambda e: None, emulated=(1, 2), **kw):
    """An emulator (tweaked before it starts) and a controller not yet brought up, on a
    virtual bus of their own."""
    name = f"bu{next(_buses)}"
    buses = [open_bus(f"virtual:{name}"), open_bus(f"virtual:{name}")]
    emu = EmulatorProcess(paper, buses[0], EmulatorOptions(nodes=emulated, listen_first=0.0))
    tweak(emu)
    th, stop = emu.start()
    try:
        supervision, joints = kw.pop("supervision", None), kw.pop("joints", None)
        options = ControllerOptions(wait_for_drives=0.0, **kw)  # a missing drive fails at once
        yield emu, ControllerProcess(buses[1], options, supervision=supervision, joints=joints)
    finally:
        stop.set()
        th.join(5)
        for b in buses:
            b.shutdown()


def bring_up_against(paper, tweak, **kw):
    with emulator_and_controller(paper, tweak, **kw) as (_, controller):
        controller.bring_up()


def test_bring_up_fails_with_the_node_and_what_it_said(paper):
    with pytest.raises(DriveError, match=r"node 3: no SDO answer for 0x1000:0"):
        bring_up_against(paper, lambda e: None, nodes=(1, 3))

    def no_cst(e):
        e.core.drives[1].od[0x6502] = 1 << 7  # CSP only

    with pytest.raises(
        DriveError, match=r"node 2: supported drive modes 0x00000080 lack cyclic synchronous torque"
    ):
        bring_up_against(paper, no_cst)

    def in_fault(e):
        e.core.drives[0].raise_fault(0x8250, "test")

    with pytest.raises(
        DriveError, match=r"node 1: is in fault \(statusword 0x[0-9A-F]{4}, error code 0x8250\)"
    ):
        bring_up_against(paper, in_fault)
    bring_up_against(paper, in_fault, reset_faults=True)  # and --reset-faults clears it


def test_bring_up_writes_the_rig_pdo_mapping_where_a_drive_differs(paper):
    def other_defaults(e):
        # node 1 as many real drives report its TPDO1 (RTR bit set), otherwise the rig's mapping
        e.core.drives[0].od[0x1800, 1] = pdo.COB_ID_NO_RTR | 0x181
        # node 2 fresh from its maker: TPDO2 off and unmapped, a wrong RPDO1 entry
        od = e.core.drives[1].od
        od[0x1801, 1] |= pdo.COB_ID_INVALID
        od[0x1A01, 0] = 0
        od[0x1A01, 1] = 0
        od[0x1600, 2] = pdo.mapping_value(0x6040, 0, 16)

    with emulator_and_controller(paper, other_defaults) as (emu, c):
        assert configure_pdos(c.master, 1) == []  # node 1 already has the rig's mapping
        c.bring_up()  # rewrites node 2's RPDO1 and TPDO2
        od = emu.core.drives[1].od
        assert od[0x1801, 1] == 0x282 and od[0x1A01, 0] == 1
        assert od[0x1A01, 1] == pdo.TPDO2_SPEC.mapping_values()[0]
        assert od[0x1600, 2] == pdo.RPDO1_SPEC.mapping_values()[1]
        assert c.command(m.encode(m.Configure(duration=0.01))).ok
        for _ in range(50):  # enabling needs both TPDOs of node 2: they flow again
            c.step_lockstep()
        assert c.core.mode == Mode.HOLD, c.core.abort_reason


def test_bring_up_names_a_pdo_the_drive_will_not_take(paper):
    def foreign_cob_id(e):
        e.core.drives[0].od[0x1800, 1] = 0x190  # a COB-ID this drive cannot be moved off

    with pytest.raises(
        DriveError,
        match=r"node 1: TPDO1 COB-ID 0x190, transmission type 1, mapping \[0x6041:0/16, 0x6064:0/32, "
        r"0x6077:0/16\], the rig needs TPDO1 COB-ID 0x181, .*writing it failed: refused 0x1800:1: "
        r"SDO abort 0x06090030",
    ):
        bring_up_against(paper, foreign_cob_id)


def test_status_is_json(rig):
    st = rig.controller.status()
    assert msgspec.json.decode(msgspec.json.encode(st))["mode"] == "hold"
    assert replace(st, mode="x").mode == "x"


def test_hold_settings_must_be_positive():
    with pytest.raises(ValueError, match=r"hold settle_position must be a finite number > 0, got -0.001"):
        HoldGains(settle_position=-1e-3)
    assert HoldGains(settle_position=0.02, settle_velocity=0.2).settle_position == 0.02


def test_in_lockstep_a_missing_tpdo_stops_the_trial_rather_than_make_it_inexact(paper):
    r = OneProcessRig(mirrored(paper, 1), tpdo_timeout=0.01)
    try:
        assert r.emulator.request(m.encode(m.InjectFaults(drop_fraction=0.02, seed=3))).ok
        assert start(r).ok
        s = run_until_idle(r)
        assert s.aborted and s.fault == "timing" and "no TPDO for 1 cycles" in s.reason
    finally:
        r.close()


def test_a_cycle_past_its_deadline_still_takes_the_tpdos_waiting_for_it():
    """A stall of the controller itself (the machine's, a loaded host's) is not a drive's TPDO
    missing: what already waits in the socket when the deadline has passed counts."""
    name = f"late{next(_buses)}"
    drives, own = open_bus(f"virtual:{name}"), open_bus(f"virtual:{name}")
    try:
        c = ControllerProcess(own, ControllerOptions(wait_for_drives=0.0))
        c.inbox.new_cycle()
        for node in (1, 2):
            for f in (pdo.encode_tpdo1(node, 0x0237, 0, 0), pdo.encode_tpdo2(node, 0)):
                drives.send(to_message(f))
        assert c._collect(time.perf_counter_ns() - 1) > 0
        assert c.inbox.complete and c.inbox.missed == 0
    finally:
        for b in (drives, own):
            b.shutdown()


@pytest.mark.parametrize(("clock", "said"), [("lockstep", "within 1 s"), ("realtime", "within 0.5 s")])
def test_a_lockstep_bring_up_waits_for_an_sdo_answer_as_long_as_for_a_tpdo(clock, said):
    """Lockstep keeps no deadline: a loaded host's stall of the emulator must not end its
    bring-up (it did, at 0.5 s); realtime keeps a real drive's SDO answer time."""
    name = f"sdo{next(_buses)}"
    own = open_bus(f"virtual:{name}")
    try:
        c = ControllerProcess(own, ControllerOptions(clock=clock, tpdo_timeout=1.0, wait_for_drives=0.0))
        with pytest.raises(DriveError, match=said):
            c.master.upload(1, 0x1000, 0)
    finally:
        own.shutdown()


def test_a_trial_stopped_between_its_cycles_leaves_the_sync_sent_ahead_answered_and_the_next_exact(paper):
    """In a lockstep trial the next SYNC goes with the RPDOs, so a command between two cycles
    finds it out already. An abort there ends the trial; that SYNC's TPDOs are read and
    supervised as any frame between cycles (no 'more TPDOs than SYNCs'), and the iteration run
    again after it equals the simulator's, bit for bit."""
    from rig.offline.simulate import simulate
    from rig.scenario import controllers

    twin = mirrored(paper, 1)
    ref = simulate(twin, controllers(twin, ["AILC"])[0], keep_traces=True)
    r = OneProcessRig(twin)
    try:
        c = r.controller
        assert start(r, i=0).ok
        for _ in range(200):
            c.step_lockstep()
        assert c.core.mode == Mode.TRIAL and 0 < c.core.k < twin.samples
        # every cycle sent a SYNC (or had it sent ahead): the drives have one more than the cycles
        deadline = time.monotonic() + 5.0
        while r.emulator.core.syncs != c.cycles + 1 and time.monotonic() < deadline:
            time.sleep(0.001)
        assert r.emulator.core.syncs == c.cycles + 1, (r.emulator.core.syncs, c.cycles)
        assert c.command(m.encode(m.Abort(reason="between cycles"))).ok
        for _ in range(20):
            c.step_lockstep()
        assert (c.summaries[-1].aborted, c.summaries[-1].fault) == (True, "command")
        assert c.command(m.encode(m.Enable())).ok
        for _ in range(200):
            c.step_lockstep()
        assert c.core.mode == Mode.HOLD
        got = r.run_iteration("AILC", 0)
        s = c.summaries[-1]
        assert not s.aborted and s.samples == twin.samples, s.reason
        assert np.array_equal(got, ref.traces[0])
        assert not [e.text for e in c.events if "bus" in e.text or "TPDO" in e.text]
        # the SYNC sent ahead of the stopped trial's next cycle is the only one without a cycle:
        # no later cycle took it for its own
        assert r.emulator.core.syncs == c.cycles + 1, (r.emulator.core.syncs, c.cycles)
    finally:
        r.close()
