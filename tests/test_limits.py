"""Limits that protect a real arm, against the controller's pure core: a joint stopped before
it leaves its range or goes too fast, a trial's torque beyond its limit refused, the hold
clamped, a move target outside refused."""

import itertools
import math

import numpy as np
import pytest

from rig import messages as m
from rig.arm.kinematics import planar2_kinematics
from rig.config import load
from rig.controller.core import ControllerCore, DriveInfo, Feedback, Supervision, TrialPlan
from rig.controller.options import ControllerOptions
from rig.controller.process import ControllerProcess
from rig.drive import nmt as nmt_codec
from rig.drive import pdo
from rig.drive.device import EmulatedDrive, JointSample
from rig.drive.transport import open_bus
from rig.errors import ScenarioError
from rig.plant_emulator.options import EmulatorOptions
from rig.plant_emulator.process import EmulatorProcess
from rig.units import rad_to_increments
from rig.vocabulary import FaultKind, Mode
from tests.conftest import PAPER
from tests.rig_helpers import OneProcessRig, with_joints

INC = 1 << 20
_buses = itertools.count()
ENABLED = 0x27


def feedback(q, qd=(0.0, 0.0)):
    return tuple(
        Feedback(ENABLED, rad_to_increments(q[j], INC), 0, rad_to_increments(qd[j], INC)) for j in (0, 1)
    )


def core(**limits) -> ControllerCore:
    drives = (DriveInfo(1, INC, 100.0, 32767), DriveInfo(2, INC, 100.0, 32767))
    xd = np.tile([1.0, 1.0], (101, 1))
    c = ControllerCore(planar2_kinematics((1.0, 1.0)), drives, xd, np.zeros_like(xd), Supervision(**limits))
    c.enable()
    c.cycle(feedback((0.0, 1.0)))
    assert c.mode == Mode.HOLD
    return c


def test_a_joint_is_stopped_before_it_reaches_a_position_limit():
    c = core(position_limits=((-1.0, 1.0), (-3.0, 3.0)), stop_time=0.05)
    c.cycle(feedback((0.9, 1.0), (1.0, 0.0)))  # 0.95 rad within 50 ms: inside
    assert c.mode == Mode.HOLD
    out = c.cycle(feedback((0.9, 1.0), (3.0, 0.0)))  # 1.05 rad within 50 ms: it would leave
    assert c.mode == Mode.STOPPED and c.fault == FaultKind.LIMIT
    assert (
        "joint 1 at 0.9000 rad, 3.000 rad/s: would leave its limits [-1, 1] rad within 0.05 s"
        in c.abort_reason
    )
    assert out.controlwords == (0x02, 0x02) and out.permille == (0, 0)  # quick stop, no torque


def test_a_joint_too_fast_is_stopped_naming_its_limit():
    c = core(velocity_limits=(10.0, 2.0))
    c.cycle(feedback((0.0, 1.0), (0.0, 2.5)))
    assert (
        c.fault == FaultKind.LIMIT
        and "joint 2 at 2.500 rad/s: beyond its speed limit 2 rad/s" in c.abort_reason
    )


def test_a_trial_asking_more_torque_than_its_limit_stops_and_the_hold_is_clamped():
    c = core(torque_limits=(5.0, 5.0))
    out = c.cycle(feedback((0.3, 1.0)))  # the hold pulls hard back to (0, 1): clamped, not stopped
    assert c.mode == Mode.HOLD and abs(out.permille[0]) == 50  # 5 N m of 100 N m rated
    c.cycle(feedback((0.0, 1.0)))
    c.start_trial(TrialPlan(1, (1000.0, 1000.0), (0.0, 0.0), 0.0, (0.0, 0.0), (0.0, 0.0)))
    result = c.cycle(feedback((0.0, 1.0))).finished
    assert result is not None and result.aborted and result.fault == FaultKind.LIMIT
    assert "beyond its torque limit 5 N m" in result.reason


def test_a_move_outside_the_limits_is_refused(paper):
    rig = OneProcessRig(paper)
    try:
        c = rig.controller
        c.core.supervision = Supervision(position_limits=((-1.0, 1.0), (-1.0, 2.0)))
        reply = c.command(m.MoveTo(q=(1.5, 0.5)))
        assert (
            not reply.ok
            and "move refused: joint 1 at 1.5000 rad is outside its limits [-1, 1] rad" in reply.error
        )
        assert c.command(m.MoveTo(q=(0.5, 0.5))).ok
    finally:
        rig.close()


def test_the_scenario_names_limits_it_cannot_use():
    with pytest.raises(ScenarioError, match=r"limits.position\[1\] must be \[min, max\] with min < max"):
        load(PAPER, ["limits.position=[[-1, 1], [2, 1]]"])
    s = load(PAPER)
    sup = Supervision.for_scenario(s, max_missing=3)
    assert sup.position_limits == tuple(j.position for j in s.joints) and sup.max_missing == 3
    assert all(lo < -math.pi and hi > math.pi for lo, hi in sup.position_limits)  # generous for the paper


def test_bring_up_writes_the_joint_range_as_the_drives_software_limits(paper):
    """Through the joint mapping: gear 2:1 and an inverted joint 2 with an offset; a drive without
    0x607D is run all the same (the controller's check is what every drive gets)."""
    geared = with_joints(paper, gear_ratio=(2, 1), direction=(1, -1), zero_offset=(0, 1000))
    name = f"lim{next(_buses)}"
    buses = [open_bus(f"virtual:{name}"), open_bus(f"virtual:{name}")]
    emu = EmulatorProcess(geared, buses[0], EmulatorOptions(listen_first=0.0))
    th, stop = emu.start()
    try:
        sup = Supervision(position_limits=((-1.0, 1.0), (-0.5, 2.0)))
        c = ControllerProcess(
            buses[1], ControllerOptions(wait_for_drives=0.0), supervision=sup, joints=geared.joint_settings()
        )
        c.bring_up()
        od1, od2 = (d.od for d in emu.core.drives)
        assert (od1[0x607D, 1], od1[0x607D, 2]) == (
            rad_to_increments(-1.0, 2 * INC),
            rad_to_increments(1.0, 2 * INC),
        )
        # joint 2 inverted: its upper joint limit is the drive's lower one
        assert (od2[0x607D, 1], od2[0x607D, 2]) == (
            1000 - rad_to_increments(2.0, INC),
            1000 + rad_to_increments(0.5, INC),
        )
        c.shut_down()
    finally:
        stop.set()
        th.join(5)
        for b in buses:
            b.shutdown()


def test_an_emulated_drive_faults_outside_its_software_limits():

    d = EmulatedDrive(1)
    d.receive(nmt_codec.encode_command(nmt_codec.NmtCommand.START, 0), 0.0)
    d.od[0x6060] = 10  # CST
    for cw in (0x06, 0x07, 0x0F):  # shutdown, switch on, enable operation
        d.receive(pdo.encode_rpdo1(1, cw, 0), 0.0)
    assert d.torque_on
    d.od[0x607D, 1], d.od[0x607D, 2] = -1000, 1000
    frames = d.on_sync(1, 0.0, JointSample(0.1, 0.0))  # 0.1 rad: 16689 increments
    emcys = [f for f in frames if f.can_id == 0x81]
    assert emcys and int.from_bytes(emcys[0].data[:2], "little") == 0x8612
    assert d.psm.state.value == "fault" and "outside the software limits [-1000, 1000]" in d.fault_reason
