"""Nobody but the rig moves the arm, frame by frame against the pure cores: bus supervision
(rig.drive.buswatch), one owner per run (rig.runtime.ownership), bounded commands
(rig.controller.limits), and what the emulated drives see of a second SYNC producer."""

import math

import numpy as np
import pytest

from rig import messages as m
from rig.arm.kinematics import planar2_kinematics
from rig.config import load
from rig.controller.core import ControllerCore, DriveInfo, Feedback
from rig.controller.limits import CommandLimits, check_configure, check_start
from rig.drive import nmt, pdo, sdo, sync
from rig.drive.buswatch import TPDO_EXPECTED_WITHIN, BusRules, BusWatch, DrivesPresent, ForeignMaster
from rig.drive.device import EmulatedDrive, JointSample
from rig.drive.emcy import ErrorCode
from rig.drive.frame import Frame
from rig.drive.nmt import NmtCommand, NmtState
from rig.runtime.ownership import Client, OwnedError, Ownership, client_from, owner_of
from rig.vocabulary import FaultKind, Mode
from tests.conftest import PAPER

DRIVES = (1, 2)


def tpdos(node: int) -> list[Frame]:
    return [pdo.encode_tpdo1(node, 0x27, 0, 0), pdo.encode_tpdo2(node, 0)]


def watched_cycles(w: BusWatch, cycles: int) -> None:
    """Cycles of a well-behaved bus: a SYNC, then each drive's TPDOs."""
    for _ in range(cycles):
        w.sync_sent()
        for n in DRIVES:
            for f in tpdos(n):
                assert w.frame(f) is None


def test_a_well_behaved_bus_breaks_no_rule():
    w = BusWatch(DRIVES)
    for n in DRIVES:  # boot-up and pre-operational heartbeats before the drives are started
        assert w.frame(nmt.encode_heartbeat(n, NmtState.BOOTUP)) is None
        assert w.frame(nmt.encode_heartbeat(n, NmtState.PRE_OPERATIONAL)) is None
        assert w.frame(Frame(0x580 + n, bytes(8))) is None  # SDO answers
    watched_cycles(w, 100)
    for n in DRIVES:
        assert w.frame(nmt.encode_heartbeat(n, NmtState.OPERATIONAL)) is None


@pytest.mark.parametrize(
    ("frame", "cob_id", "words"),
    [
        (sync.encode(7), 0x080, "a SYNC it did not send"),
        (sync.encode(None), 0x080, "another SYNC producer"),
        (nmt.encode_command(NmtCommand.STOP, 0), 0x000, "an NMT command it did not send"),
        (pdo.encode_rpdo1(1, 0x0F, 100), 0x201, "an RPDO for node 1 from another device"),
        (Frame(0x302, bytes(8)), 0x302, "an RPDO for node 2"),
        (sdo.download_request(1, 0x6072, 0, (1).to_bytes(2, "little")), 0x601, "an SDO request to node 1"),
        (nmt.encode_heartbeat(127, NmtState.OPERATIONAL), 0x77F, "the master's own id"),
        (nmt.encode_heartbeat(9, NmtState.BOOTUP), 0x709, "neither a drive, the master nor a node expected"),
    ],
)
def test_another_senders_frame_is_named_by_its_cob_id(frame, cob_id, words):
    w = BusWatch(DRIVES)
    watched_cycles(w, 3)
    v = w.frame(frame)
    assert v is not None and v.cob_id == cob_id and words in v.text, v


def test_a_node_the_configuration_expects_may_send_its_heartbeat():
    w = BusWatch(DRIVES, BusRules(expected=(9,)))
    assert w.frame(nmt.encode_heartbeat(9, NmtState.OPERATIONAL)) is None
    assert w.frame(nmt.encode_heartbeat(10, NmtState.OPERATIONAL)) is not None


def test_a_tpdo_more_than_the_syncs_sent_is_another_producer():
    w = BusWatch(DRIVES)
    watched_cycles(w, 5)
    w.sync_sent()
    assert w.frame(pdo.encode_tpdo1(1, 0x27, 5, 0)) is None
    v = w.frame(pdo.encode_tpdo1(1, 0x27, 99, 0))  # the same COB-ID twice in one cycle
    assert v is not None and v.cob_id == 0x181 and "once more than the SYNCs sent" in v.text
    assert w.frame(pdo.encode_tpdo2(2, 0)) is None  # the others are still owed theirs


def test_a_drive_catching_up_after_a_stall_is_not_a_second_producer():
    w = BusWatch(DRIVES)
    watched_cycles(w, 2)
    for _ in range(40):  # a 40 ms stall of the drives: SYNCs go out, nothing comes back
        w.sync_sent()
    for _ in range(40):  # then they answer every SYNC queued meanwhile
        for n in DRIVES:
            for f in tpdos(n):
                assert w.frame(f) is None
    assert w.frame(pdo.encode_tpdo1(1, 0x27, 0, 0)) is not None  # and not one more


@pytest.mark.parametrize("period,window", [(0.001, 1000), (0.002, 500), (0.004, 250), (0.01, 100)])
def test_lost_tpdos_are_forgiven_after_a_while_so_a_producer_cannot_hide_behind_them(period, window):
    """The while is a time (TPDO_EXPECTED_WITHIN), counted in SYNCs of the period."""
    w = BusWatch(DRIVES, period=period)
    assert w.expected_for == window == round(TPDO_EXPECTED_WITHIN / period)
    for _ in range(window + 10):  # TPDOs lost for longer than any catch-up
        w.sync_sent()
    w.sync_sent()
    owed = sum(1 for _ in range(window + 5) if w.frame(pdo.encode_tpdo1(1, 0x27, 0, 0)) is None)
    assert owed == window


def test_tpdos_before_the_masters_first_sync_are_left_from_before_it():
    w = BusWatch(DRIVES)
    assert w.frame(pdo.encode_tpdo1(1, 0x27, 0, 0)) is None


def test_a_drive_that_boots_or_leaves_operational_mid_run_is_named():
    w = BusWatch(DRIVES)
    assert w.frame(nmt.encode_heartbeat(1, NmtState.OPERATIONAL)) is None
    watched_cycles(w, 3)
    v = w.frame(nmt.encode_heartbeat(1, NmtState.BOOTUP))
    assert v is not None and "node 1 booted mid-run" in v.text
    v = w.frame(nmt.encode_heartbeat(2, NmtState.STOPPED))
    assert v is not None and "node 2 left operational mid-run (heartbeat: stopped)" in v.text


def test_before_bring_up_another_master_is_heard_by_what_it_sends():
    heard = ForeignMaster(DRIVES)
    for f in [*tpdos(1), nmt.encode_heartbeat(1, NmtState.OPERATIONAL)]:
        heard.frame(f)  # drives alone: a master may have left them running
    assert heard.heard() == []
    for f in [
        sync.encode(3),
        nmt.encode_heartbeat(127, NmtState.OPERATIONAL),
        sync.encode(4),
        pdo.encode_rpdo1(2, 0x0F, 0),
    ]:
        heard.frame(f)
    assert heard.heard() == ["SYNC", "heartbeat 0x77F", "RPDOs 0x202"]


def test_an_emulator_hears_drives_with_its_node_ids():
    present = DrivesPresent(DRIVES)
    for f in [
        sync.encode(1),
        nmt.encode_heartbeat(127, NmtState.OPERATIONAL),
        pdo.encode_rpdo1(1, 0, 0),
        nmt.encode_heartbeat(5, NmtState.OPERATIONAL),
    ]:
        present.frame(f)  # a master, and another node: not drives with these ids
    assert present.heard() == []
    present.frame(nmt.encode_heartbeat(2, NmtState.OPERATIONAL))
    present.frame(pdo.encode_tpdo1(1, 0, 0, 0))
    assert present.heard() == [0x702, 0x181]


# --- the controller's core stops on a violation, in every mode that drives the arm ----------


def core_in_hold() -> ControllerCore:
    drives = (DriveInfo(1, 4096, 10.0, 1000), DriveInfo(2, 4096, 10.0, 1000))
    xd = np.zeros((11, 2))
    c = ControllerCore(planar2_kinematics((1.0, 1.0)), drives, xd, xd)
    c.enable()
    fb = (Feedback(0x27, 0, 0, 0), Feedback(0x27, 0, 0, 0))
    c.cycle(fb)
    assert c.mode == Mode.HOLD
    return c


def test_a_bus_violation_quick_stops_the_drives_and_names_the_cause():
    c = core_in_hold()
    fb = (Feedback(0x27, 0, 0, 0), Feedback(0x27, 0, 0, 0))
    out = c.cycle(fb, bus=["a SYNC it did not send (COB-ID 0x080): another SYNC producer"])
    assert c.mode == Mode.STOPPED and c.fault == FaultKind.BUS
    assert c.abort_reason is not None and "COB-ID 0x080" in c.abort_reason
    assert any(e.startswith("abort: a SYNC it did not send") for e in out.events)


# --- the emulated drives see a second SYNC producer too --------------------------------------


def test_an_emulated_drive_reports_a_sync_counter_out_of_sequence():
    d = EmulatedDrive(1)
    d.receive(nmt.encode_command(NmtCommand.START, 0), 0.0)
    sample = JointSample(0.0, 0.0)
    frames = []
    for i, counter in enumerate((1, 2, 3, 9, 10)):  # 9: somebody else's SYNC
        frames += d.on_sync(counter, 0.001 * i, sample)
    emcys = [f for f in frames if f.can_id == 0x081]
    assert len(emcys) == 1 and int.from_bytes(emcys[0].data[:2], "little") == ErrorCode.SYNC_SEQUENCE
    assert d.rejected["sync_out_of_sequence"] == 1
    assert d.psm.state.value != "fault"  # a warning: the master decides


# --- one owner per run --------------------------------------------------------------------------


def test_the_first_claim_owns_and_others_are_told_who_does():
    own = Ownership()
    a, b = Client.new("supervisor A (run a.mcap)"), Client.new("supervisor B (run b.mcap)")
    own.admit(None, claim=False, read_only=False)  # unowned: anyone (scripts, tests)
    own.admit(a, claim=True, read_only=False)
    own.admit(a, claim=False, read_only=False)
    for other in (b, None):
        with pytest.raises(OwnedError, match=r"^busy: owned by supervisor A \(run a\.mcap\)$") as refused:
            own.admit(other, claim=other is b, read_only=False)
        assert owner_of(refused.value) == "supervisor A (run a.mcap)"
    own.admit(b, claim=False, read_only=True)  # the status is open to all
    assert own.release() == a
    own.admit(b, claim=True, read_only=False)
    assert own.owner == b


def test_a_claim_needs_a_token():
    with pytest.raises(ValueError, match="claim needs a run token") as refused:
        Ownership().admit(None, claim=True, read_only=False)
    assert owner_of(refused.value) is None


@pytest.mark.parametrize(
    "attachment",
    [
        None,
        b"",
        b"nonsense",
        b'{"token": ""}',
        b'{"token": "", "who": ""}',
        b'{"token": 1, "who": "x"}',
        b"{" * 5000,
    ],
)
def test_an_attachment_that_is_not_a_client_is_no_client(attachment):
    assert client_from(attachment) is None


def test_a_client_survives_its_attachment():
    c = Client.new("supervisor x")
    assert client_from(c.encode()) == c


# --- bounded commands ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def limits():
    return CommandLimits.for_scenario(load(PAPER))


def test_the_limits_are_the_scenarios_largest_scheduled_gains(limits):
    paper = load(PAPER)
    from rig.scenario import controllers

    gains = []
    for c in controllers(paper):
        for i in paper.iteration_numbers:
            kp, kd = c.gains(i, paper.gains)
            gains += [*kp, *kd]
    assert limits.max_gain >= max(gains) and math.isfinite(limits.max_gain)
    assert limits.reach == sum(paper.arm.link_lengths) and (limits.joints, limits.axes) == (2, 2)


@pytest.mark.parametrize(
    ("fields", "named"),
    [
        ({"duration": 1e9}, "duration"),
        ({"duration": 2.0, "center": (1e300, 0.0)}, "reach"),
        ({"duration": 2.0, "radius": 5.0}, "reach"),
        ({"duration": 2.0, "angular_frequency": 1e9}, "angular_frequency"),
    ],
)
def test_a_configure_out_of_bounds_is_refused_naming_the_field(limits, fields, named):
    with pytest.raises(ValueError, match=named):
        check_configure(m.Configure(**fields), limits)


def test_numbers_beyond_a_double_are_refused_naming_the_field():
    with pytest.raises(ValueError, match=r"out of range - at `\$.phase`"):
        m.decode_command(b'{"cmd": "configure", "duration": 2.0, "phase": 1e999}', m.ControllerCommand)


def test_non_finite_fields_are_refused(limits):
    with pytest.raises(ValueError, match="phase must be finite"):
        check_configure(m.Configure(duration=2.0, phase=math.inf), limits)


def start(**kw):
    base = {
        "iteration": 1,
        "kp": (60.0, 60.0),
        "kd": (60.0, 60.0),
        "alpha": 0.75,
        "lp": (60.0, 60.0),
        "ld": (60.0, 60.0),
    }
    return m.StartIteration(**{**base, **kw})


def test_a_start_within_the_schedule_passes_and_beyond_it_is_refused(limits):
    check_start(start(), limits)
    with pytest.raises(
        ValueError, match=r"kp \[1e\+12, 60\] is beyond the scenario's largest scheduled gain"
    ):
        check_start(start(kp=(1e12, 60.0)), limits)
    with pytest.raises(ValueError, match="alpha x lp"):
        check_start(start(alpha=1e9), limits)
    with pytest.raises(ValueError, match="iteration"):
        check_start(start(iteration=10**9), limits)
    with pytest.raises(ValueError, match="lead"):
        check_start(start(lead=10**6), limits)


def test_between_trials_the_settings_are_read_one_at_a_time_and_paced():
    from rig.controller.guard import SETTINGS_EVERY_CYCLES, BusGuard
    from rig.controller.settings import WATCHED

    guard = BusGuard(DRIVES, BusRules())
    for n in DRIVES:
        for w in WATCHED:
            guard.settings.expect(n, w, 0)
    sent = []
    for cycle in range(1, 200):
        req = guard.settings_request(cycle)
        if req is not None:
            sent.append(cycle)
            asked = sdo.decode_request(req.data)
            answer = sdo.upload_response(req.can_id - 0x600, asked.index, asked.sub, bytes(4))
            assert guard.settings_answer(answer.can_id - 0x580, answer.data) is None
    assert all(b - a >= SETTINGS_EVERY_CYCLES for a, b in zip(sent, sent[1:], strict=False))
    assert guard.read_again and guard.settings.rounds >= 1


def test_the_inbox_keeps_a_cycles_tpdos_and_every_emcy_and_sdo_answer_until_taken():
    from rig.controller.inbox import Inbox
    from rig.drive import emcy

    box = Inbox((1, 2))
    late = pdo.encode_tpdo1(1, 0x0237, 111, 5)  # a TPDO of the cycle before: dropped at the SYNC
    assert box.frame(late)
    assert not box.frame(emcy.encode(2, 0x8400, 0x01))  # kept across the SYNC
    box.new_cycle()
    assert box.feedback[0].position is None and not box.complete and box.missed == 2
    for f in (
        pdo.encode_tpdo1(1, 0x0237, 222, 7),
        pdo.encode_tpdo2(1, -9),
        pdo.encode_tpdo1(2, 0x0237, 333, 0),
    ):
        assert box.frame(f)
    assert not box.complete and box.missed == 1
    assert box.frame(pdo.encode_tpdo1(1, 0x0237, 223, 7))  # again: the newest, still one of two
    assert not box.complete
    assert box.frame(pdo.encode_tpdo2(2, 4))
    assert box.complete and box.missed == 0
    assert (box.feedback[0].position, box.feedback[0].velocity, box.feedback[1].velocity) == (223, -9, 4)
    # what is not a drive's TPDO of the right length does not count
    for f in (Frame(0x181, b"\x00" * 7), Frame(0x183, b"\x00" * 8), Frame(0x080, b""), Frame(0x701, b"\x05")):
        assert not box.frame(f)
    assert not box.frame(Frame(0x582, bytes([0x4B, 0x72, 0x60, 0, 0x10, 0, 0, 0])))
    assert box.take_emcys() == [(1, 0x8400)] and box.take_emcys() == []  # joint 2's drive, node 2
    assert box.take_sdo_answers() == [(2, bytes([0x4B, 0x72, 0x60, 0, 0x10, 0, 0, 0]))]


@pytest.mark.parametrize("period,window", [(0.001, 100), (0.004, 25), (0.01, 10)])
def test_an_unanswered_settings_read_is_asked_again_after_a_time_not_a_count(period, window):
    from rig.controller.guard import SETTINGS_ANSWER_WITHIN, SETTINGS_EVERY_CYCLES, BusGuard
    from rig.controller.settings import WATCHED

    guard = BusGuard(DRIVES, BusRules(), period)
    assert window == round(SETTINGS_ANSWER_WITHIN / period)
    for n in DRIVES:
        for w in WATCHED:
            guard.settings.expect(n, w, 0)
    sent = [c for c in range(1, 3 * window + 10) if guard.settings_request(c) is not None]
    # nothing answers: each read waits out the window, then the next goes
    assert sent[0] == SETTINGS_EVERY_CYCLES and len(sent) >= 3
    assert all(b - a == window + 1 for a, b in zip(sent, sent[1:], strict=False))
