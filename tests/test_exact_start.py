"""An exact start in realtime: the emulator's reset armed for the SYNC whose counter the
controller names as the trial's first, taking effect there and nowhere else (issue 23)."""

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


def test_the_counter_of_a_sync_some_syncs_ahead_and_how_far_ahead_one_is():
    assert sync.after(0, 1) == 1  # no SYNC yet: the first carries 1
    assert sync.after(238, 5) == 3 and sync.after(7, 240) == 7
    assert sync.ahead(3, 238) == 5 and sync.ahead(7, 7) == 0 and sync.ahead(6, 7) == 239
    assert sync.most_sent(0.0, 0.001) == 3 and sync.most_sent(0.0105, 0.001) == 13


@pytest.mark.parametrize("clock", [Clock.REALTIME, Clock.LOCKSTEP])
def test_an_armed_reset_takes_effect_at_the_sync_with_its_counter_and_at_no_other(clock):
    sm = started(clock)
    at = sync.after(sm.counter, 3)
    assert sm.em.arm_reset(TARGET, at) == 3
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
    armed.em.arm_reset(TARGET, sync.next_counter(armed.counter))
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
        sm.em.arm_reset(TARGET, 1)
    for _ in range(10):
        sm.cycle()
    last = sm.counter
    with pytest.raises(
        RefusedError, match=f"reset at SYNC {last} refused: that SYNC has passed \\(it was the last"
    ):
        sm.em.arm_reset(TARGET, last)
    gone = sync.after(last, sync.COUNTER_MAX - 4)
    with pytest.raises(
        RefusedError,
        match=f"SYNC {gone} refused: that SYNC has passed \\(4 SYNCs before the last one, {last}\\)",
    ):
        sm.em.arm_reset(TARGET, gone)
    # more than HORIZON ahead is as far behind as it is ahead: refused as passed
    far = sync.after(last, sync.HORIZON + 1)
    with pytest.raises(RefusedError, match=f"SYNC {far} refused: that SYNC has passed"):
        sm.em.arm_reset(TARGET, far)
    with pytest.raises(RefusedError, match="needs its counter 1..240, got 0"):
        sm.em.arm_reset(TARGET, 0)
    assert sm.em.reset_armed == 0  # none of them armed
    assert sm.em.arm_reset(TARGET, sync.after(last, sync.HORIZON)) == sync.HORIZON


def test_an_armed_reset_whose_sync_never_comes_is_dropped_and_says_so():
    sm = started(Clock.REALTIME)
    at = sync.after(sm.counter, 2)
    sm.em.arm_reset(TARGET, at)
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
    sm.em.arm_reset(TARGET, sync.after(sm.counter, 5))
    sm.send(Frame(0x080, b""))
    assert sm.em.reset_armed == 0 and "came without a counter" in sm.em.reset_missed
    # a reset when commanded drops what was armed
    sm.cycle()
    sm.em.arm_reset(TARGET, sync.after(sm.counter, 5))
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
    rig.em.arm_reset(TARGET, at)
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
                iteration=0, kp=(1.0, 1.0), kd=(1.0, 1.0), alpha=0.0, lp=(0.0, 0.0), ld=(0.0, 0.0), start_in=5
            )
        )
        assert not reply.ok and reply.error == (
            "start_in 5 refused: in lockstep no SYNC runs between trials, and a trial starts at once"
        )
    finally:
        rig.close()


def test_a_trial_started_syncs_ahead_with_the_reset_armed_for_its_first_sync_equals_the_simulator(
    paper, monkeypatch
):
    """The controller's realtime start, its cycles stepped by hand against a lockstep emulator
    (whose physics moves one period a SYNC, holding between trials as well): the trial begins at
    the SYNC whose counter the reply named, the reset armed for it takes effect there, and every
    sample equals the offline twin's, to the bit, as a lockstep trial does. Before each start the
    hold cycles until the drives' settings are read again; a start before that is refused."""
    # stepped by hand, not on a clock: a cycle waits for its TPDOs as long as a lockstep one
    monkeypatch.setattr(process, "TPDO_WAIT_OF_PERIOD", 500.0)
    twin = mirrored(paper, 1)
    ref = simulate(twin, controllers(twin, ["AILC"])[0], keep_traces=True)
    rig = OneProcessRig(twin)
    ctl, emu = rig.controller, rig.emulator
    ctl.realtime = True
    rc = controllers(twin, ["AILC"])[0]
    state = [float(x) for x in initial_state(twin)]
    q0, qd0 = tuple(state[:2]), tuple(state[2:])

    def step() -> None:
        ctl.cycle_once()
        ctl._between_cycles()

    try:
        for j, i in enumerate((0, 1)):
            kp, kd = rc.gains(i, twin.gains)
            alpha, lp, ld = rc.learning_gains(i, twin.gains)
            start = m.StartIteration(
                iteration=i, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld, lead=rc.lead, start_in=7
            )
            if i == 0:
                early = ctl.command(start)
                assert not early.ok and "settings are not yet all read again" in early.error
            for _ in range(2000):
                if ctl.status().settings_read:
                    break
                step()
            payload, dist, fric = conditions(twin, i)
            assert emu.request(m.encode(m.SetScenario(payload=payload, disturbance=dist, friction=fric))).ok
            reply = ctl.command(start)  # served between cycles, where the next is a pending start's
            ctl._start_pending()
            assert reply.ok, reply.error
            assert reply.first_sync == sync.after(ctl.master.sync_counter, 7)
            armed = emu.request(m.encode(m.Reset(q=q0, qd=qd0, at_sync=reply.first_sync)))
            assert armed.ok and armed.status.reset_armed == reply.first_sync
            for _ in range(5):  # held
                step()
                assert ctl.core.mode == Mode.HOLD
            step()
            assert ctl.core.mode == Mode.TRIAL and ctl.core.k == 0  # begun: its first SYNC is next
            step()
            assert ctl.core.k == 1 and ctl.master.sync_counter == reply.first_sync
            while ctl.core.mode == Mode.TRIAL:
                step()
            s = ctl.summaries[-1]
            assert not s.aborted and s.samples == twin.samples, s.reason
            assert s.timing.missed_first == 0
            assert np.array_equal(ctl.core.trace, ref.traces[j]), f"iteration {i}: the trace differs"
            status = emu.request(m.encode(m.GetStatus())).status
            assert (status.reset_armed, status.reset_at, status.reset_missed) == (0, reply.first_sync, "")
        # armed too late: the SYNC has passed, and the emulator says so
        reply = ctl.command(
            m.StartIteration(iteration=2, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld, start_in=1)
        )
        assert not reply.ok  # the settings are read again only after some cycles of hold
        for _ in range(2000):
            if ctl.status().settings_read:
                break
            step()
        reply = ctl.command(
            m.StartIteration(iteration=2, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld, start_in=1)
        )
        ctl._start_pending()
        step()
        assert ctl.core.k == 1 and ctl.master.sync_counter == reply.first_sync
        late = emu.request(m.encode(m.Reset(q=q0, qd=qd0, at_sync=reply.first_sync)))
        assert not late.ok and late.error == (
            f"a reset at SYNC {reply.first_sync} refused: that SYNC has passed (it was the last one)"
        )
    finally:
        rig.close()
