"""An exact start in realtime: the emulator's reset armed first for a SYNC ahead, taking effect
there and nowhere else, and only then the controller's trial started at that SYNC, refused where it
has passed (a whole counter cycle late included), so that no trial runs without its reset."""

import numpy as np
import pytest

from rig import messages as m
from rig.controller import process
from rig.drive import nmt, pdo, sdo, sync
from rig.drive.cia402 import Command
from rig.drive.frame import Frame
from rig.drive.od import DataType, pack
from rig.errors import RefusedError
from rig.offline.simulate import controllers, initial_state, simulate
from rig.plant_emulator.core import EmulatorConfig, PlantEmulator
from rig.scenario import conditions
from rig.units import TWO_PI
from rig.vocabulary import Clock, Mode
from tests.drive_helpers import STATE0, ScriptedMaster, paper_plant
from tests.rig_helpers import OneProcessRig, mirrored

INC = 1 << 20
TARGET = np.array([0.5, -0.7, 0.3, -0.2])


def increments(x: float) -> int:
    return round(x * INC / TWO_PI)


def started(clock: Clock) -> ScriptedMaster:
    """A master whose drives are enabled and whose arm moves under a torque for a few SYNCs."""
    sm = ScriptedMaster(clock=clock)
    sm.bring_up()
    for _ in range(5):
        sm.cycle((300, -200))
    return sm


def sampled(got: dict) -> tuple[int, int, int, int]:
    (a1, a2), (b1, b2) = got[1], got[2]
    return a1.position, b1.position, a2.velocity, b2.velocity


AT_TARGET = (increments(0.5), increments(-0.7), increments(0.3), increments(-0.2))


def arm(em: PlantEmulator, counter: int) -> int:
    """A reset armed for counter with a deadline far enough not to be what refuses it."""
    return em.arm_reset(TARGET, counter, em.sync_count + sync.COUNTER_MAX)


def test_the_counter_of_a_sync_some_syncs_ahead_and_how_far_ahead_one_is():
    assert sync.after(0, 1) == 1  # no SYNC yet: the first carries 1
    assert sync.after(238, 5) == 3 and sync.after(7, 240) == 7
    assert sync.ahead(3, 238) == 5 and sync.ahead(7, 7) == 0 and sync.ahead(6, 7) == 239
    # a SYNC counts for those lost before it, and a repeated counter for a whole cycle: never fewer
    assert sync.step(9, 8) == 1 and sync.step(11, 8) == 3 and sync.step(2, 239) == 3
    assert sync.step(8, 8) == sync.COUNTER_MAX and sync.step(None, 8) == sync.step(5, None) == 1


def test_the_emulator_counts_the_syncs_lost_by_the_counters_step():
    sm = started(Clock.REALTIME)
    assert sm.em.sync_count == sm.em.syncs == 5
    sm.counter = sync.after(sm.counter, 2)  # two SYNCs lost on their way
    sm.cycle()
    assert (sm.em.syncs, sm.em.sync_count) == (6, 8)


@pytest.mark.parametrize("clock", [Clock.REALTIME, Clock.LOCKSTEP])
def test_an_armed_reset_takes_effect_at_the_sync_with_its_counter_and_at_no_other(clock):
    sm = started(clock)
    at = sync.after(sm.counter, 3)
    assert arm(sm.em, at) == 3
    assert sm.em.reset_armed == at and sm.em.reset_at == 0
    for _ in range(2):  # the SYNCs before it: the arm goes on as it was
        got, _ = sm.cycle((300, -200))
        assert sampled(got) != AT_TARGET and sm.em.k > 0
    got, _ = sm.cycle((300, -200))
    # that SYNC's TPDOs are the reset state; it is sample 0, with no torque acting yet
    assert sampled(got) == AT_TARGET
    assert (sm.em.k, sm.em.t, sm.em.truth().tau) == (0, 0.0, (0.0, 0.0))
    assert (sm.em.reset_armed, sm.em.reset_at, sm.em.reset_missed) == (0, at, "")
    got, _ = sm.cycle((300, -200))
    assert sm.em.k == 1 and sampled(got) != AT_TARGET  # and once: the next SYNC moves on


def test_an_armed_reset_at_the_next_sync_is_lockstep_s_reset_to_the_frame():
    """Lockstep keeps its reset when commanded; one armed for the next SYNC gives the same frames
    and the same physics from there on, to the bit."""
    now, armed = started(Clock.LOCKSTEP), started(Clock.LOCKSTEP)
    now.em.reset(TARGET)
    arm(armed.em, sync.next_counter(armed.counter))
    since = len(now.log), len(armed.log)
    for k in range(50):
        now.cycle((k * 7 % 300, -150))
        armed.cycle((k * 7 % 300, -150))
    assert now.log[since[0] :] == armed.log[since[1] :]
    assert now.em.state.tobytes() == armed.em.state.tobytes() and now.em.k == armed.em.k == 49


def test_a_reset_for_a_sync_that_has_passed_is_refused_naming_the_cause():
    sm = ScriptedMaster(clock=Clock.REALTIME)
    sm.bring_up()
    with pytest.raises(RefusedError, match="refused: no SYNC with a counter has come yet"):
        arm(sm.em, 1)
    for _ in range(10):
        sm.cycle()
    last = sm.counter
    with pytest.raises(
        RefusedError, match=f"reset at SYNC {last} refused: that SYNC has passed \\(it was the last"
    ):
        arm(sm.em, last)
    gone = sync.after(last, sync.COUNTER_MAX - 4)
    with pytest.raises(
        RefusedError,
        match=f"SYNC {gone} refused: that SYNC has passed \\(4 SYNCs before the last one, {last}\\)",
    ):
        arm(sm.em, gone)
    # more than HORIZON ahead is as far behind as it is ahead: refused as passed
    far = sync.after(last, sync.HORIZON + 1)
    with pytest.raises(RefusedError, match=f"SYNC {far} refused: that SYNC has passed"):
        arm(sm.em, far)
    with pytest.raises(RefusedError, match="needs its counter 1..240, got 0"):
        arm(sm.em, 0)
    assert sm.em.reset_armed == 0  # none of them armed
    assert arm(sm.em, sync.after(last, sync.HORIZON)) == sync.HORIZON


def test_a_reset_named_a_whole_counter_cycle_late_is_refused_not_armed_for_the_next_cycle():
    """The counter picked from a count the emulator had, the reset asked for 250 SYNCs later (a
    supervisor starved that long): its counter alone reads as one to come, 90 SYNCs ahead, but the
    deadline counted from what the emulator had counted refuses it; a reset in time is armed."""
    sm = started(Clock.REALTIME)
    seen, ahead = sm.em.sync_count, 100
    counter = sync.after(sm.counter, ahead)  # the controller's last SYNC is the emulator's here
    arm_by = seen + ahead + sync.HORIZON
    for _ in range(250):
        sm.cycle()
    assert 0 < sync.ahead(counter, sm.em.counter) <= sync.HORIZON  # what the counter alone says
    with pytest.raises(RefusedError, match=f"reset at SYNC {counter} refused: armed too late to tell"):
        sm.em.arm_reset(TARGET, counter, arm_by)
    assert sm.em.reset_armed == 0
    # the deadline is the bound itself: the last count before it still tells the cycles apart
    sm2 = started(Clock.REALTIME)
    seen, counter = sm2.em.sync_count, sync.after(sm2.counter, ahead)
    for _ in range(ahead + sync.HORIZON - 1):
        sm2.cycle()
    with pytest.raises(RefusedError, match="that SYNC has passed \\(119 SYNCs before the last one"):
        sm2.em.arm_reset(TARGET, counter, seen + ahead + sync.HORIZON)
    sm2.cycle()
    with pytest.raises(RefusedError, match="armed too late"):
        sm2.em.arm_reset(TARGET, counter, seen + ahead + sync.HORIZON)
    sm3 = started(Clock.REALTIME)
    seen, counter = sm3.em.sync_count, sync.after(sm3.counter, ahead)
    sm3.cycle()
    assert sm3.em.arm_reset(TARGET, counter, seen + ahead + sync.HORIZON) == ahead - 1


def test_an_armed_reset_cancelled_does_not_take_effect():
    sm = started(Clock.REALTIME)
    at = sync.after(sm.counter, 2)
    arm(sm.em, at)
    assert sm.em.cancel_reset() and not sm.em.cancel_reset()
    for _ in range(3):
        got, _ = sm.cycle((300, -200))
        assert sampled(got) != AT_TARGET and sm.em.k > 0
    assert (sm.em.reset_armed, sm.em.reset_at, sm.em.reset_missed) == (0, 0, "")
    # a reset armed again replaces the one armed before
    arm(sm.em, sync.after(sm.counter, 5))
    arm(sm.em, sync.after(sm.counter, 2))
    sm.cycle()
    got, _ = sm.cycle()
    assert sampled(got) == AT_TARGET and sm.em.reset_armed == 0


def test_an_armed_reset_whose_sync_never_comes_is_dropped_and_says_so():
    sm = started(Clock.REALTIME)
    at = sync.after(sm.counter, 2)
    arm(sm.em, at)
    sm.cycle()
    sm.counter = at  # SYNC `at` lost on its way: the next one the emulator sees carries at + 1
    got, _ = sm.cycle()
    assert sampled(got) != AT_TARGET and sm.em.reset_armed == 0 and sm.em.reset_at == 0
    before = sync.after(at, -1 + sync.COUNTER_MAX)
    assert sm.em.reset_missed == (
        f"the reset armed for SYNC {at} did not take effect: its SYNC never came (the SYNCs went "
        f"from {before} to {sync.next_counter(at)})"
    )
    assert sm.em.counters()["armed_reset_missed"] == 1
    # a SYNC without a counter cannot be told to be the one either
    arm(sm.em, sync.after(sm.counter, 5))
    sm.send(Frame(0x080, b""))
    assert sm.em.reset_armed == 0 and "came without a counter" in sm.em.reset_missed
    # a reset when commanded drops what was armed
    sm.cycle()
    arm(sm.em, sync.after(sm.counter, 5))
    sm.em.reset(STATE0)
    assert sm.em.reset_armed == 0 and sm.em.reset_missed == ""


class TwoBuses:
    """The paper's two drives, node 1 on bus 0 and node 1 on bus 1, SYNCs sent on each in turn."""

    def __init__(self) -> None:
        config = EmulatorConfig(node_ids=(1, 1), buses=(0, 1), clock=Clock.REALTIME)
        self.em = PlantEmulator(config, paper_plant(), STATE0)
        self.now = 0.0
        self.counter = 0
        self.em.boot_on_buses(self.now)
        for b in (0, 1):
            self.em.receive(b, sdo.download_request(1, 0x6060, 0, pack(DataType.INTEGER8, 10)), self.now)
            self.em.receive(b, nmt.encode_command(nmt.NmtCommand.START, 0), self.now)
            for cw in (Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION):
                self.em.receive(b, pdo.encode_rpdo1(1, cw, 0), self.now)

    def sync_on(self, b: int) -> dict[int, tuple[int, int]]:
        """SYNC on bus b; each bus's drive's (position, velocity), where it answered."""
        out = self.em.receive(b, sync.encode(self.counter), self.now)
        t1 = {k: pdo.decode_tpdo1(f.data) for k, f in out if f.can_id == 0x181}
        t2 = {k: pdo.decode_tpdo2(f.data) for k, f in out if f.can_id == 0x281}
        return {k: (t1[k].position, t2[k].velocity) for k in t1 if k in t2}

    def cycle(self) -> dict[int, tuple[int, int]]:
        self.now += 0.001
        self.counter = sync.next_counter(self.counter)
        answered = self.sync_on(0) | self.sync_on(1)
        for b in (0, 1):
            self.em.receive(b, pdo.encode_rpdo1(1, Command.ENABLE_OPERATION, 250), self.now)
        return answered


def test_on_several_buses_an_armed_reset_takes_effect_once_at_the_sync_instant():
    """The cycle runs once its SYNC was seen on every bus, and the reset with it: once, before
    either bus's drive samples, so both buses' TPDOs are the reset state."""
    rig = TwoBuses()
    for _ in range(5):
        assert len(rig.cycle()) == 2
    at = sync.next_counter(rig.counter)
    arm(rig.em, at)
    rig.now += 0.001
    rig.counter = at
    assert rig.sync_on(0) == {} and rig.em.reset_armed == at  # one bus's SYNC alone: no cycle yet
    both = rig.sync_on(1)
    reset = {0: (increments(0.5), increments(0.3)), 1: (increments(-0.7), increments(-0.2))}
    assert both == reset
    assert (rig.em.reset_at, rig.em.k, rig.em.syncs) == (at, 0, 6)
    # once: the next SYNC instant moves on from the reset state, under the torque sent since
    assert rig.cycle() != reset and (rig.em.k, rig.em.syncs) == (1, 7)


# --- the controller's start SYNCs ahead, against the emulator ------------------------------------


def test_a_start_syncs_ahead_is_refused_in_lockstep(paper):
    rig = OneProcessRig(mirrored(paper, 1))
    try:
        reply = rig.controller.command(
            m.StartIteration(
                iteration=0, kp=(1.0, 1.0), kd=(1.0, 1.0), alpha=0.0, lp=(0.0, 0.0), ld=(0.0, 0.0), at_sync=5
            )
        )
        assert not reply.ok and reply.error == (
            "at_sync 5 refused: in lockstep no SYNC runs between trials, and a trial starts at once"
        )
    finally:
        rig.close()


class SteppedRig:
    """The controller's realtime start, its cycles stepped by hand against a lockstep emulator
    (whose physics moves one period a SYNC, holding between trials as well)."""

    def __init__(self, paper, monkeypatch) -> None:
        # stepped by hand, not on a clock: a cycle waits for its TPDOs as long as a lockstep one
        monkeypatch.setattr(process, "TPDO_WAIT_OF_PERIOD", 500.0)
        self.twin = mirrored(paper, 1)
        self.ref = simulate(self.twin, controllers(self.twin, ["AILC"])[0], keep_traces=True)
        self.rig = OneProcessRig(self.twin)
        self.ctl, self.emu = self.rig.controller, self.rig.emulator
        self.ctl.realtime = True
        self.rc = controllers(self.twin, ["AILC"])[0]
        state = [float(x) for x in initial_state(self.twin)]
        self.q0, self.qd0 = tuple(state[:2]), tuple(state[2:])

    def step(self) -> None:
        self.ctl.cycle_once()
        self.ctl._between_cycles()

    def start(self, i: int, at_sync: int) -> m.StartIteration:
        kp, kd = self.rc.gains(i, self.twin.gains)
        alpha, lp, ld = self.rc.learning_gains(i, self.twin.gains)
        return m.StartIteration(
            iteration=i, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld, lead=self.rc.lead, at_sync=at_sync
        )

    def settings_read(self) -> None:
        for _ in range(2000):
            if self.ctl.status().settings_read:
                return
            self.step()
        raise AssertionError("the drives' settings were never read again")

    def emulator(self, cmd) -> m.EmulatorReply:
        return self.emu.request(m.encode(cmd))

    def arm(self, ahead: int) -> tuple[int, int, m.EmulatorReply]:
        """The supervisor's order: the emulator's count, the controller's, then the reset armed
        for the SYNC `ahead` past the controller's last; that SYNC's count and counter."""
        seen = self.emulator(m.GetStatus()).status.sync_count
        st = self.ctl.status()
        at, counter = st.cycles + ahead, sync.after(st.sync_counter, ahead)
        reset = m.Reset(q=self.q0, qd=self.qd0, at_sync=counter, arm_by=seen + ahead + sync.HORIZON)
        return at, counter, self.emulator(reset)

    def close(self) -> None:
        self.rig.close()


@pytest.fixture
def stepped(paper, monkeypatch):
    r = SteppedRig(paper, monkeypatch)
    yield r
    r.close()


def test_a_trial_started_at_the_sync_its_reset_was_armed_for_equals_the_simulator(stepped):
    """The reset armed first, then the trial started at that SYNC: it begins there, the reset
    takes effect there, and every sample equals the offline twin's, to the bit, as a lockstep
    trial does. Before each start the hold cycles until the drives' settings are read again; a
    start before that is refused."""
    r, ctl = stepped, stepped.ctl
    for j, i in enumerate((0, 1)):
        if i == 0:
            early = ctl.command(r.start(i, ctl.cycles + 7))
            assert not early.ok and "settings are not yet all read again" in early.error
        r.settings_read()
        payload, dist, fric = conditions(r.twin, i)
        assert r.emulator(m.SetScenario(payload=payload, disturbance=dist, friction=fric)).ok
        at, counter, armed = r.arm(7)
        assert armed.ok and armed.status.reset_armed == counter
        reply = ctl.command(r.start(i, at))  # served between cycles, where the next is a pending start's
        ctl._start_pending()
        assert reply.ok, reply.error
        for _ in range(5):  # held
            r.step()
            assert ctl.core.mode == Mode.HOLD
        r.step()
        assert ctl.core.mode == Mode.TRIAL and ctl.core.k == 0  # begun: its first SYNC is next
        r.step()
        assert ctl.core.k == 1 and (ctl.cycles, ctl.master.sync_counter) == (at, counter)
        while ctl.core.mode == Mode.TRIAL:
            r.step()
        s = ctl.summaries[-1]
        assert not s.aborted and s.samples == r.twin.samples, s.reason
        assert s.timing.missed_first == 0
        assert np.array_equal(ctl.core.trace, r.ref.traces[j]), f"iteration {i}: the trace differs"
        status = r.emulator(m.GetStatus()).status
        assert (status.reset_armed, status.reset_at, status.reset_missed) == (0, counter, "")


def test_a_start_at_a_sync_passed_is_refused_and_nothing_runs_or_is_learned(stepped):
    """The SYNC named has been sent by the time the start comes (the reset armed in time, the
    supervisor starved after), or is the one about to be, or lies a whole counter cycle back with
    the very counter of one to come: refused, judged by the count of SYNCs sent, which never laps.
    Nothing is pending, no summary comes, the learning memory is as it was."""
    r, ctl = stepped, stepped.ctl
    r.settings_read()
    memory = ctl.core.H.copy()
    at, counter, armed = r.arm(3)
    assert armed.ok
    for _ in range(3):
        r.step()
    assert ctl.cycles == at  # its SYNC sent: the reset took effect under the hold, no trial there
    for late, why in (
        (at, f"a start at SYNC {at} refused: that SYNC has passed (the controller has sent {at})"),
        (at - 2, f"a start at SYNC {at - 2} refused: that SYNC has passed"),
    ):
        reply = ctl.command(r.start(0, late))
        assert not reply.ok and reply.error.startswith(why), reply.error
    # a whole counter cycle late: its counter is the one the SYNC 10 ahead will carry
    while ctl.cycles + 10 - sync.COUNTER_MAX < 1:  # a cycle of the counter run first
        r.step()
    lap = ctl.cycles + 10 - sync.COUNTER_MAX
    assert sync.after(ctl.master.sync_counter, 10) == sync.after(1, lap - 1)  # the same counter
    reply = ctl.command(r.start(0, lap))
    assert not reply.ok and "that SYNC has passed" in reply.error
    too_far = ctl.cycles + sync.HORIZON + 1
    reply = ctl.command(r.start(0, too_far))
    assert not reply.ok and f"more than {sync.HORIZON} SYNCs ahead" in reply.error
    assert ctl._pending_start is None
    for _ in range(20):
        r.step()
        assert ctl.core.mode == Mode.HOLD
    assert ctl.summaries == [] and np.array_equal(ctl.core.H, memory)


def test_a_trial_whose_first_sync_a_drive_did_not_answer_ends_before_its_first_step(stepped):
    """The reset armed, the start accepted, but the drives silent at the trial's first SYNC (as
    where that SYNC was lost on its way to the emulator, and its reset with it): the controller
    ends the trial there as not an exact start, and nothing is learned."""
    r, ctl = stepped, stepped.ctl
    r.settings_read()
    memory = ctl.core.H.copy()
    at, _, armed = r.arm(3)
    assert armed.ok
    assert ctl.command(r.start(0, at)).ok
    ctl._start_pending()
    r.step()
    r.step()  # the trial begins after this cycle; its first SYNC is next
    assert ctl.core.mode == Mode.TRIAL and ctl.core.k == 0
    assert r.emulator(m.InjectFaults(silent=True)).ok
    r.step()
    s = ctl.summaries[-1]
    assert (
        s.aborted
        and s.fault == "timing"
        and s.reason == (f"not an exact start: 2 drive(s) did not answer the trial's first SYNC ({at})")
    )
    assert ctl.core.mode == Mode.STOPPED and np.array_equal(ctl.core.H, memory)
