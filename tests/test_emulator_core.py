"""The plant emulator's core driven by a scripted master, frame by frame (no bus)."""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rig.arm.kernels import step
from rig.arm.kinematics import planar2_kinematics, workspace
from rig.drive import emcy, nmt, pdo, sdo, sync
from rig.drive.cia402 import Command, PowerState, state_from_statusword
from rig.drive.emcy import ErrorCode
from rig.drive.frame import Frame
from rig.drive.od import DataType, DriveSettings
from rig.plant_emulator.core import EmulatorConfig, FaultInjection, PlantEmulator
from rig.units import TWO_PI
from rig.vocabulary import Clock, Timing
from tests.drive_helpers import STATE0, ScriptedMaster, paper_plant

INC = 1 << 20


def emcys(frames, node=None):
    return [
        (f.can_id - 0x80, emcy.decode(f.data).code)
        for f in frames
        if 0x81 <= f.can_id <= 0xFF and (node is None or f.can_id == 0x80 + node)
    ]


def test_boot_up_messages_and_identity_over_sdo():
    m = ScriptedMaster()
    assert m.log == [Frame(0x701, b"\x00"), Frame(0x702, b"\x00")]
    r = m.sdo_read(1, 0x1000)
    assert r.kind == "upload" and int.from_bytes(r.data, "little") == 0x00020192
    assert int.from_bytes(m.sdo_read(2, 0x608F, 1).data, "little") == INC
    assert int.from_bytes(m.sdo_read(2, 0x6502).data, "little") & (1 << 9)
    # heartbeat in pre-operational at the 0x1017 period (100 ms)
    assert m.tick(0.0) == [Frame(0x701, b"\x7f"), Frame(0x702, b"\x7f")]
    assert m.tick(0.05) == []
    assert len(m.tick(0.051)) == 2


def test_walk_to_operation_enabled_and_tpdos_match_physics():
    m = ScriptedMaster()
    m.bring_up()
    got, _ = m.cycle()
    for n, j in ((1, 0), (2, 1)):
        t1, t2 = got[n]
        assert state_from_statusword(t1.statusword) == PowerState.OPERATION_ENABLED
        assert t1.position == round(STATE0[j] * INC / TWO_PI)
        assert t2.velocity == round(STATE0[j + 2] * INC / TWO_PI)
    # the RPDO sent after this SYNC acts from the next SYNC on (cia402): 250 per mille of 100 N m
    m.cycle((250, -100))
    assert m.em.truth().tau == (0.0, 0.0)
    got, _ = m.cycle((250, -100))
    assert m.em.truth().tau == (25.0, -10.0)
    assert got[1][0].torque == 250 and got[2][0].torque == -100
    s = m.em.state
    assert got[1][0].position == round(s[0] * INC / TWO_PI)


def test_enable_without_cst_mode_is_refused():
    m = ScriptedMaster()
    m.send(pdo.encode_rpdo1(1, 0x06, 0))  # not operational yet: RPDO ignored
    assert m.em.counters()["node1.pdo_not_operational"] == 1
    from rig.drive import nmt

    m.send(nmt.encode_command(nmt.NmtCommand.START, 1))
    for cw in (0x06, 0x07, 0x0F):
        m.send(pdo.encode_rpdo1(1, cw, 0))
    assert m.em.drives[0].psm.state == PowerState.SWITCHED_ON
    r = m.sdo_write(1, 0x6060, 0, DataType.INTEGER8, 8)  # CSP: not supported
    assert r.kind == "abort" and r.abort_code == sdo.AbortCode.VALUE_RANGE


def _open_loop(timing, torques):
    m = ScriptedMaster(timing=timing)
    m.bring_up()
    m.em.reset(STATE0)
    states = []
    for tq in torques:
        m.cycle(tq)
        states.append(m.em.state.copy())
    return states


@pytest.mark.parametrize("timing,delay", [(Timing.IDEAL, 0), (Timing.CIA402, 1)])
def test_lockstep_physics_equals_the_offline_integrator(timing, delay):
    rng = np.random.default_rng(1)
    torques = [tuple(int(x) for x in rng.integers(-300, 300, 2)) for _ in range(300)]
    states = _open_loop(timing, torques)
    # offline: the command sent after sample k acts over [t_{k+delay}, t_{k+delay+1})
    p, s = paper_plant(), STATE0.copy()
    applied = [(0.0, 0.0)] * delay + [(a / 10.0, b / 10.0) for a, b in torques]
    ref = []
    kin, ws = planar2_kinematics((1.0, 1.0)), workspace(2, 2)
    for k in range(len(torques)):
        step(kin, p, k * 0.001, s, np.array(applied[k]), 0.001, 1, True, ws.frames, ws.dyn, ws.stages)
        ref.append(s.copy())
    # state after SYNC k+1 (states[k]) is the offline state at t_{k+1}... shifted by the first SYNC
    err = max(np.abs(a[:2] - b[:2]).max() for a, b in zip(states[1:], ref[:-1], strict=True))
    assert err < 1e-9


def test_a_physics_step_made_ahead_is_taken_only_where_it_is_the_one_the_sync_would_make():
    """The emulator process has the core make the next SYNC's physics step after each answer
    (step_ahead). Beside a core that never makes one, through a change of each kind between
    SYNCs, every frame and state are the same bit for bit, and the step is made on the SYNC's
    path only after a change it depends on."""
    ahead, plain = ScriptedMaster(ahead=True), ScriptedMaster()
    on_path = []
    integrate = ahead.em._integrate

    def counted(t, dt, substeps, state=None):
        if state is None:  # the SYNC's own step, not one made ahead
            on_path.append(k)
        integrate(t, dt, substeps, state)

    ahead.em._integrate = counted
    between = {
        15: lambda m: m.em.set_plant(paper_plant(payload=3.0)),
        25: lambda m: m.send(pdo.encode_rpdo1(1, Command.DISABLE_OPERATION, 0)),  # its torque off
        30: lambda m: m.send(pdo.encode_rpdo1(1, Command.ENABLE_OPERATION, 0)),
        40: lambda m: m.em.reset(STATE0 * 0.5),
        50: lambda m: m.em.state.__setitem__(0, 0.7),  # behind the core's back
    }
    for m in (ahead, plain):
        m.bring_up()
    for k in range(70):
        torques = (round(300 * math.sin(k / 7)), round(-200 * math.cos(k / 5)))
        _, got = ahead.cycle(torques)
        _, want = plain.cycle(torques)
        assert got == want and ahead.em.state.tobytes() == plain.em.state.tobytes(), k
        if k in between:
            between[k](ahead)
            between[k](plain)
    # after the plant's change, the disable, the enable the next cycle's RPDO makes (its brake
    # let go) and the state's change; a reset's SYNC makes no step
    assert on_path == [16, 26, 27, 51]


def test_lockstep_is_deterministic():
    rng = np.random.default_rng(2)
    torques = [tuple(int(x) for x in rng.integers(-500, 500, 2)) for _ in range(200)]

    def run():
        m = ScriptedMaster()
        m.bring_up()
        for tq in torques:
            m.cycle(tq)
        return m.log

    assert run() == run()


def test_sync_loss_faults_the_drives_and_fault_reset_recovers():
    m = ScriptedMaster(clock=Clock.REALTIME)
    m.bring_up()
    for _ in range(5):
        m.cycle((100, 100))
    assert m.em.truth().tau == (10.0, 10.0)
    out = m.tick(0.009)  # 9 ms without SYNC: within the 10-period tolerance
    assert emcys(out) == []
    out = m.tick(0.002)
    assert sorted(emcys(out)) == [(1, ErrorCode.SYNC_LOST), (2, ErrorCode.SYNC_LOST)]
    assert m.em.truth().tau == (0.0, 0.0)
    got, _ = m.cycle((100, 100))
    assert state_from_statusword(got[1][0].statusword) == PowerState.FAULT
    assert m.em.drives[0].fault_reason.startswith("no SYNC for")
    # fault reset on the rising edge of bit 7, then the usual walk
    out = m.send(pdo.encode_rpdo1(1, Command.FAULT_RESET, 0))
    assert emcys(out) == [(1, ErrorCode.NO_ERROR)]
    for cw in (0x06, 0x0F):
        m.send(pdo.encode_rpdo1(1, cw, 0))
    got, _ = m.cycle((100,), nodes=(1,))
    assert state_from_statusword(got[1][0].statusword) == PowerState.OPERATION_ENABLED


def test_lockstep_pauses_are_not_sync_loss_but_a_silent_master_still_faults_the_drives():
    m = ScriptedMaster()  # lockstep
    m.bring_up(heartbeat_ms=500)
    m.send(Frame(0x700 + 127, b"\x05"))
    m.cycle()
    for _ in range(150):  # a minute between trials, heartbeats going on: no plant time passes
        m.send(Frame(0x700 + 127, b"\x05"))
        assert emcys(m.tick(0.4)) == []
    assert all(d.psm.state == PowerState.OPERATION_ENABLED for d in m.em.drives)
    got, _ = m.cycle()  # and the next trial goes on
    assert state_from_statusword(got[1][0].statusword) == PowerState.OPERATION_ENABLED
    assert sorted(emcys(m.tick(0.6))) == [(1, ErrorCode.HEARTBEAT_LOST), (2, ErrorCode.HEARTBEAT_LOST)]


def test_master_heartbeat_loss_faults_the_drives():
    m = ScriptedMaster()
    m.bring_up(heartbeat_ms=100)
    frames = [f for _ in range(150) for f in m.cycle()[1]]
    assert emcys(frames) == []  # supervision starts at the first heartbeat seen
    m.send(Frame(0x700 + 127, b"\x05"))
    frames = [f for _ in range(95) for f in m.cycle()[1]]
    assert emcys(frames) == []
    frames = [f for _ in range(10) for f in m.cycle()[1]]
    assert sorted(emcys(frames)) == [(1, ErrorCode.HEARTBEAT_LOST), (2, ErrorCode.HEARTBEAT_LOST)]
    assert all(d.psm.state == PowerState.FAULT for d in m.em.drives)
    assert m.em.truth().tau == (0.0, 0.0)


def test_torque_limit_clamps_and_warns_once():
    m = ScriptedMaster()
    m.bring_up()
    m.sdo_write(1, 0x6072, 0, DataType.UNSIGNED16, 200)
    m.cycle((500, 0))
    _, out = m.cycle((500, 0))
    assert emcys(out) == [(1, ErrorCode.EXCESS_TORQUE)]
    got, out = m.cycle((500, 0))
    assert emcys(out) == [] and got[1][0].torque == 200 and got[1][0].statusword & (1 << 11)
    assert m.em.truth().tau[0] == 20.0


def test_joint_speed_limit_faults():
    m = ScriptedMaster(state=np.array([0.2, 1.1, 60.0, 0.0]))
    m.bring_up()
    _, out = m.cycle()
    assert emcys(out) == [(1, ErrorCode.VELOCITY_LIMIT)]
    assert m.em.drives[0].psm.state == PowerState.FAULT
    assert m.em.drives[1].psm.state == PowerState.OPERATION_ENABLED


def test_malformed_input_is_answered_counted_and_ignored():
    m = ScriptedMaster()
    m.bring_up()
    m.cycle((100, 0))
    out = m.send(Frame(0x201, b"\x0f\x00\x64"))  # RPDO one byte short
    assert emcys(out) == [(1, ErrorCode.PDO_LENGTH)]
    r = m.sdo_read(1, 0x5555)
    assert r.kind == "abort" and r.abort_code == 0x06020000
    assert m.send(Frame(0x321, b"\x01")) == []  # unknown COB-ID
    assert m.send(Frame(0x080, b"\x00\x01")) == []  # malformed SYNC
    c = m.em.counters()
    assert c["node1.pdo_length"] == 1 and c["unknown_cob_id"] == 1 and c["node1.sdo_refused"] == 1
    assert c["sync_malformed"] == 1
    assert m.em.drives[0].target_permille == 100  # the good command still stands


def _snapshot(m):
    return (
        # 0x1003 aside: the error history records the EMCY a malformed frame is answered with
        [
            (
                d.nmt_state,
                d.psm.state,
                d.target_permille,
                d.active_permille,
                {k: v for k, v in d.od.values.items() if k[0] != 0x1003},
            )
            for d in m.em.drives
        ],
        m.em.state.tobytes(),
        m.em.k,
    )


def _unknown(c):
    """Not NMT, not SYNC, not our drives' RPDO/SDO, not the master's heartbeat."""
    ours = c & 0x780 in (0x200, 0x600, 0x700) and c & 0x7F in (1, 2, 127)
    return c not in (0x000, 0x080) and not ours


garbage = st.one_of(
    st.tuples(st.integers(0, 0x7FF).filter(_unknown), st.binary(max_size=8)),
    # our RPDO1 / SDO / NMT / SYNC with a wrong length
    st.tuples(st.sampled_from([0x201, 0x202]), st.binary(max_size=8).filter(lambda d: len(d) != 4)),
    st.tuples(st.sampled_from([0x601, 0x602]), st.binary(max_size=7)),
    st.tuples(st.just(0x000), st.binary(max_size=8).filter(lambda d: len(d) != 2)),
    st.tuples(st.just(0x080), st.binary(min_size=2, max_size=8)),
)


@settings(max_examples=300, suppress_health_check=[HealthCheck.function_scoped_fixture], deadline=None)
@given(st.lists(garbage, max_size=20))
def test_garbage_never_raises_nor_changes_state(frames):
    m = ScriptedMaster()
    m.bring_up()
    m.cycle((50, -50))
    before = _snapshot(m)
    for cid, data in frames:
        m.send(Frame(cid, data))
    assert _snapshot(m) == before


def test_fault_injection_drop_corrupt_delay_silent():
    m = ScriptedMaster()
    m.bring_up()
    m.em.faults = FaultInjection(drop_fraction=1.0)
    got, _ = m.cycle()
    assert got[1] == (None, None)
    m.em.faults = FaultInjection(corrupt=1)
    _, out = m.cycle()
    assert sum(1 for f in out if f.can_id == 0x181 and len(f.data) == 7) == 1
    m.em.faults = FaultInjection(delay_syncs=2)
    g1, _ = m.cycle()
    g2, _ = m.cycle()
    g3, _ = m.cycle()
    assert g1[1] == (None, None) and g2[1] == (None, None) and g3[1][0] is not None
    m.em.faults = FaultInjection(silent=True)
    assert m.cycle()[1] == [] and m.sdo_read.__self__.send(sdo.upload_request(1, 0x1000, 0)) == []
    with pytest.raises(ValueError, match="drop_fraction"):
        FaultInjection(drop_fraction=2.0)


def test_realtime_clock_follows_wall_time():
    m = ScriptedMaster(clock=Clock.REALTIME, timing=Timing.CIA402)
    m.bring_up()
    m.cycle(dt=0.0)
    t0 = m.em.t
    m.cycle(dt=0.0025)
    assert m.em.t - t0 == pytest.approx(0.0025)
    with pytest.raises(ValueError, match="ideal"):
        EmulatorConfig(clock=Clock.REALTIME, timing=Timing.IDEAL)


def test_reset_places_the_arm_exactly():
    m = ScriptedMaster()
    m.bring_up()
    for _ in range(10):
        m.cycle((300, 300))
    target = np.array([0.5, -0.7, 0.0, 0.0])
    m.em.reset(target)
    got, _ = m.cycle()
    assert got[1][0].position == round(0.5 * INC / TWO_PI) and got[2][1].velocity == 0
    assert m.em.k == 0 and m.em.t == 0.0
    with pytest.raises(ValueError, match="finite"):
        m.em.reset(np.array([math.nan, 0, 0, 0]))


def test_drive_settings_come_from_configuration():
    m = ScriptedMaster(
        drives=(DriveSettings(rated_torque_mNm=20_000), DriveSettings(encoder_increments=4096))
    )
    assert int.from_bytes(m.sdo_read(1, 0x6076).data, "little") == 20_000
    assert int.from_bytes(m.sdo_read(2, 0x608F, 1).data, "little") == 4096


def test_pdo_remapping_follows_the_cia301_order():
    m = ScriptedMaster()
    U8, U32 = DataType.UNSIGNED8, DataType.UNSIGNED32
    A = sdo.AbortCode
    t1 = pdo.TPDO1_SPEC

    def write(index, sub, dtype, value):
        r = m.sdo_write(1, index, sub, dtype, value)
        return "ok" if r.kind == "download" else A(r.abort_code)

    # while the PDO is valid its mapping cannot change
    assert write(t1.mapping, 0, U8, 0) == A.DEVICE_STATE
    assert write(t1.communication, 1, U32, 0x181 | pdo.COB_ID_INVALID) == "ok"
    # entries change only at count 0
    assert write(t1.mapping, 1, U32, t1.mapping_values()[0]) == A.DEVICE_STATE
    assert write(t1.mapping, 0, U8, 0) == "ok"
    assert write(t1.mapping, 2, U32, pdo.mapping_value(0x6060, 0, 8)) == A.NOT_MAPPABLE
    assert write(t1.mapping, 2, U32, pdo.mapping_value(0x9999, 0, 32)) == A.NOT_MAPPABLE
    assert write(t1.mapping, 2, U32, pdo.mapping_value(0x6077, 0, 16)) == "ok"  # mappable, but not ours
    assert write(t1.mapping, 0, U8, 3) == A.INCOMPATIBLE  # the emulated drive has one mapping
    assert write(t1.mapping, 2, U32, pdo.mapping_value(0x6064, 0, 32)) == "ok"
    assert write(t1.mapping, 0, U8, 4) == A.VALUE_TOO_HIGH
    # transmission type 1 only (the EDS says 1..1): event-driven and acyclic are refused
    assert write(t1.communication, 2, U8, 254) == A.VALUE_TOO_HIGH
    assert write(t1.communication, 2, U8, 0) == A.VALUE_TOO_LOW
    assert write(t1.communication, 1, U32, 0x190) == A.VALUE_RANGE  # its own COB-ID only

    # with TPDO1 invalid, a SYNC brings TPDO2 only
    m.bring_up()
    got, _ = m.cycle()
    assert got[1][0] is None and got[1][1] is not None and got[2][0] is not None
    # made valid again, with the whole mapping, it is back (count first, then COB-ID)
    assert write(t1.communication, 1, U32, 0x181) == "ok"
    got, _ = m.cycle()
    assert got[1][0] is None  # count still 0: nothing to send
    assert write(t1.communication, 1, U32, 0x181 | pdo.COB_ID_INVALID) == "ok"
    assert write(t1.mapping, 0, U8, 3) == "ok"
    assert write(t1.communication, 1, U32, 0x181) == "ok"
    got, _ = m.cycle()
    assert got[1][0] is not None


def test_an_invalid_rpdo_is_ignored_and_counted():
    m = ScriptedMaster()
    m.bring_up()
    m.cycle()
    r = m.sdo_write(1, 0x1400, 1, DataType.UNSIGNED32, 0x201 | pdo.COB_ID_INVALID)
    assert r.kind == "download"
    m.cycle((300, 300))
    m.cycle((300, 300))
    drive = m.em.drives[0]
    assert drive.rejected["pdo_invalid"] >= 1 and drive.target_permille == 0


def test_an_injected_silence_lasts_its_syncs_and_a_reset_cancels_one_not_reached():
    m = ScriptedMaster()
    m.bring_up()
    m.em.reset(STATE0)
    m.em.faults = FaultInjection(silence_at=3, silence_syncs=2)
    heard = [m.cycle()[0][1] != (None, None) for _ in range(7)]
    # lockstep: the first SYNC after the reset samples k = 0, so k = 3 and 4 are the 4th and 5th
    assert heard == [True, True, True, False, False, True, True]
    assert m.em.faults.silence_at == -1  # spent
    m.em.faults = FaultInjection(silence_at=100, silence_syncs=5)
    m.em.reset(STATE0)
    assert m.em.faults.silence_at == -1


def test_a_sync_period_without_an_rpdo_is_a_late_rpdo():
    m = ScriptedMaster()
    m.bring_up()
    for _ in range(3):
        m.cycle((10, 10))
    assert [d.late_rpdo for d in m.em.drives] == [0, 0]
    m.cycle((10, 10), nodes=(1, 2))
    m.cycle((10,), nodes=(1,))  # node 2's RPDO is late (missing) for this period
    m.cycle((10, 10))
    assert [d.late_rpdo for d in m.em.drives] == [0, 1]
    m.em.reset(STATE0)
    assert [d.late_rpdo for d in m.em.drives] == [0, 0]


@pytest.mark.parametrize("clock", [Clock.LOCKSTEP, Clock.REALTIME])
def test_a_braked_joint_stands_still_until_its_drive_enables(clock):
    """Before enabling, the paper's arm under gravity does not fall (its brakes hold it, as an
    industrial arm's do); with brake = false it falls; with one drive enabled, only that joint
    moves and the held one stays exactly where it stood."""
    timing = Timing.CIA402
    braked = ScriptedMaster(clock=clock, timing=timing)
    free = ScriptedMaster(clock=clock, timing=timing, drives=(DriveSettings(brake=False),) * 2)
    for m in (braked, free):
        m.send(nmt.encode_command(nmt.NmtCommand.START, 0))
        for _ in range(50):
            m.cycle(cw=Command.DISABLE_VOLTAGE)
    assert braked.em.state.tolist() == [*STATE0[:2].tolist(), 0.0, 0.0]
    assert abs(free.em.state[0] - STATE0[0]) > 1e-3
    half = ScriptedMaster(clock=clock, timing=timing)
    half.bring_up(nodes=(1,))
    half.send(nmt.encode_command(nmt.NmtCommand.START, 0))
    for _ in range(50):
        half.cycle(torques=(0, 0), nodes=(1, 2))  # node 2 is never enabled: its brake holds
    assert half.em.drives[1].braked and not half.em.drives[0].braked
    assert half.em.state[1] == STATE0[1] and half.em.state[3] == 0.0
    assert abs(half.em.state[0] - STATE0[0]) > 1e-3


def _grid_run(clock, rk4, syncs=200):
    """A trial on an exact 1 ms SYNC grid from an armed reset (realtime) or a reset (lockstep),
    with the RPDOs, the master's heartbeat and the drives' timers at odd times between SYNCs;
    the torques from the positions sampled (closed loop: a difference grows). Every TPDO sent."""
    m = ScriptedMaster(clock=clock, rk4=rk4)
    m.bring_up()
    for _ in range(5):
        m.cycle((50, -50))
    if clock == Clock.REALTIME:
        m.em.arm_reset(STATE0, sync.next_counter(m.counter), 10**6)
    else:
        m.em.reset(STATE0)
    tpdos = []
    t0 = m.now + 0.001
    for k in range(syncs):
        m.now = t0 + k * 0.001
        m.counter = sync.next_counter(m.counter)
        out = [f for f in m.send(sync.encode(m.counter)) if f.can_id in (0x181, 0x182, 0x281, 0x282)]
        tpdos.append(out)
        pos = [pdo.decode_tpdo1(f.data).position for f in out if f.can_id in (0x181, 0x182)]
        torques = [int(300 * math.sin(p / 20000)) for p in pos]
        m.now += 0.00042
        for node, tq in zip((1, 2), torques, strict=True):
            m.send(pdo.encode_rpdo1(node, Command.ENABLE_OPERATION, tq))
        m.now += 0.0003
        m.send(Frame(0x77F, b"\x05"))  # the master's heartbeat
        m.tick(0.0001)
    return tpdos


@pytest.mark.parametrize("rk4", [False, True], ids=["euler", "rk4"])
def test_realtime_on_an_exact_sync_grid_samples_what_lockstep_does(rk4):
    """Realtime integrates each SYNC period in one step, whatever frames and timers come between:
    with Euler (the paper's) a period in pieces is another discretisation, and realtime would
    learn another plant than lockstep's. On an exact grid the TPDOs are lockstep's, to the bit."""
    lockstep, realtime = _grid_run(Clock.LOCKSTEP, rk4), _grid_run(Clock.REALTIME, rk4)
    assert len(realtime[0]) == 4
    assert realtime == lockstep


def test_a_torque_that_changes_between_syncs_acts_from_the_frame_that_changed_it():
    """A drive disabled 0.4 ms after a SYNC stops driving its joint then (its brake holds it),
    not at the next SYNC: joint 1 at that SYNC is where 0.4 ms of the latched torque took it."""
    m = ScriptedMaster(clock=Clock.REALTIME)
    m.bring_up()
    for _ in range(5):
        m.cycle((300, 300))
    s = m.em.state.copy()
    tau = np.array([d.applied_torque for d in m.em.drives])
    t = m.em.t
    m.now += 0.0004
    m.send(pdo.encode_rpdo1(1, Command.DISABLE_OPERATION, 0))
    assert m.em.drives[0].braked
    m.cycle(cw=Command.ENABLE_OPERATION, nodes=(2,), torques=(300,), dt=0.0006)
    kin, ws = planar2_kinematics((1.0, 1.0)), workspace(2, 2)
    step(kin, paper_plant(), t, s, tau, 0.0004, 1, True, ws.frames, ws.dyn, ws.stages)
    assert m.em.state[0] == s[0] and m.em.state[2] == 0.0


def test_without_syncs_the_realtime_arm_moves_on_with_the_clock():
    """A stopped master sends no SYNC: beyond 2 periods the drives' timers bring the arm up to
    the clock (the SYNC-loss check sees it as it is), not the next SYNC in one long step."""
    m = ScriptedMaster(clock=Clock.REALTIME)
    m.bring_up()
    for _ in range(5):
        m.cycle((300, 300))
    t = m.em.t
    m.tick(0.0015)
    assert m.em.t == t  # within 2 periods: the step waits for the SYNC
    m.tick(0.001)
    assert m.em.t == pytest.approx(t + 0.0025)


def _two_bus_grid_run(clock, syncs=100):
    """_grid_run's trial with each drive on a bus of its own, bus 1's SYNC 5 us after bus 0's."""
    em = PlantEmulator(
        EmulatorConfig(node_ids=(1, 1), buses=(0, 1), clock=clock, rk4=False), paper_plant(), STATE0
    )
    now = 0.0
    em.boot_on_buses(now)
    for b in (0, 1):
        em.receive(b, sdo.download_request(1, 0x6060, 0, bytes([10])), now)
        em.receive(b, nmt.encode_command(nmt.NmtCommand.START, 0), now)
        for cw in (Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION):
            em.receive(b, pdo.encode_rpdo1(1, cw, 0), now)
    counter = 0
    for _ in range(5):  # a hold before the trial, as the rig has
        now += 0.001
        counter = sync.next_counter(counter)
        for b in (0, 1):
            em.receive(b, sync.encode(counter), now + 5e-6 * b)
    if clock == Clock.REALTIME:
        em.arm_reset(STATE0, sync.next_counter(counter), 10**6)
    else:
        em.reset(STATE0)
    tpdos = []
    t0 = now + 0.001
    for k in range(syncs):
        counter = sync.next_counter(counter)
        out = []
        for b in (0, 1):
            out += [f for _, f in em.receive(b, sync.encode(counter), t0 + k * 0.001 + 5e-6 * b)]
        tpdos.append([f for f in out if f.can_id == 0x181])
        pos = [pdo.decode_tpdo1(f.data).position for f in tpdos[-1]]
        for b, p in enumerate(pos):
            tq = int(300 * math.sin(p / 20000))
            em.receive(b, pdo.encode_rpdo1(1, Command.ENABLE_OPERATION, tq), t0 + k * 0.001 + 0.0004)
        em.tick_buses(t0 + k * 0.001 + 0.0006)
    return tpdos


def test_realtime_on_two_buses_steps_each_period_once_as_lockstep_does():
    """The period is integrated up to the SYNC that runs the cycle (the last bus's), not to each
    bus's SYNC: with Euler, two pieces would be another plant."""
    lockstep, realtime = _two_bus_grid_run(Clock.LOCKSTEP), _two_bus_grid_run(Clock.REALTIME)
    assert len(realtime[0]) == 2
    assert realtime == lockstep
