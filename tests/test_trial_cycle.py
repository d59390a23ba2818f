"""The controller's trial sample in one compiled call (rig.control.trace.trial_cycle): the joint
state from the drives' units, the checks that stop a trial in their order, and the drives'
targets, each as the joint mapping and the checks' own statement give them."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rig.arm.kinematics import planar2_kinematics
from rig.control.trace import (
    GOES_ON,
    POSITION_LIMIT,
    SPEED_LIMIT,
    TORQUE_LIMIT,
    Layout,
    drive_row,
    hold_limits,
    limit_verdict,
)
from rig.controller.core import ControllerCore, DriveInfo, Feedback, Supervision, TrialPlan
from rig.drive.mapping import JointMapping
from rig.vocabulary import FaultKind, Mode

INC = 1 << 20
ENABLED = 0x27


def reference_limits(q, qd, tau, lo, hi, speed, cap, stop_time):
    """The checks as written in Python: the first joint that would leave its range within the stop
    time, is too fast, or (tau given) asks too much; (verdict, joint)."""
    for j in range(len(q)):
        ahead = q[j] + qd[j] * stop_time
        if not (lo[j] <= q[j] <= hi[j] and lo[j] <= ahead <= hi[j]):
            return POSITION_LIMIT, j
        if abs(qd[j]) > speed[j]:
            return SPEED_LIMIT, j
        if tau is not None and abs(tau[j]) > cap[j]:
            return TORQUE_LIMIT, j
    return GOES_ON, None


special = st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0])
value = st.one_of(st.floats(-4.0, 4.0), special)


@settings(max_examples=300, deadline=None)
@given(
    n=st.integers(1, 6),
    data=st.data(),
    stop_time=st.sampled_from([0.0, 0.05, 0.2]),
)
def test_the_limit_checks_are_the_python_statement_of_them(n, data, stop_time):
    q = data.draw(st.lists(value, min_size=n, max_size=n))
    qd = data.draw(st.lists(value, min_size=n, max_size=n))
    tau = data.draw(st.lists(value, min_size=n, max_size=n))
    lo = data.draw(st.lists(st.sampled_from([-math.inf, -3.0, -1.0]), min_size=n, max_size=n))
    hi = data.draw(st.lists(st.sampled_from([math.inf, 3.0, 1.0]), min_size=n, max_size=n))
    speed = data.draw(st.lists(st.sampled_from([math.inf, 2.0, 0.5]), min_size=n, max_size=n))
    cap = data.draw(st.lists(st.sampled_from([math.inf, 5.0, 1.0]), min_size=n, max_size=n))
    row = drive_row(
        [(1, 0, 4096.0, 100.0, 1000)] * n,
        list(zip(lo, hi, speed, cap, strict=True)),
        (1.0, 1.0, 1.0, stop_time),
        [False],
    )
    state, verdict = np.array(q + qd, dtype=float), np.zeros(2)
    for torque in (True, False):
        want = reference_limits(q, qd, tau if torque else None, lo, hi, speed, cap, stop_time)
        got = limit_verdict(state, row, np.array(tau), torque, verdict)
        assert (got, None if got == GOES_ON else int(verdict[0])) == want
    assert hold_limits(state, row, verdict) == reference_limits(q, qd, None, lo, hi, speed, cap, stop_time)[0]


def paper_core(supervision=None, mappings=None):
    mappings = mappings or (None, None)
    drives = tuple(DriveInfo(j + 1, INC, 100.0, 32767, mappings[j]) for j in range(2))
    xd = np.tile([1.0, 1.0], (51, 1))
    c = ControllerCore(planar2_kinematics((1.0, 1.0)), drives, xd, np.zeros_like(xd), supervision)
    return c, tuple(d.joint for d in drives)


def feedback(positions, velocities):
    return tuple(Feedback(ENABLED, p, 0, v) for p, v in zip(positions, velocities, strict=True))


@settings(max_examples=60, deadline=None)
@given(
    gear=st.sampled_from([1.0, 2.5, 101.0]),
    direction=st.sampled_from([1, -1]),
    zero=st.integers(-(2**30), 2**30),
    offsets=st.lists(st.integers(-(2**16), 2**16), min_size=4, max_size=4),  # within 0.4 rad
    kp=st.floats(0.0, 2000.0),
)
def test_a_trial_sample_converts_as_the_joint_mapping_does(gear, direction, zero, offsets, kp):
    """q, q' from the increments, the drives' per mille from the law's torque and the applied
    torque in the trace from the per mille: the mapping's own numbers, bit for bit, on a geared,
    inverted, offset joint 2."""
    geared = JointMapping(INC, 100.0, 32767, gear, direction, zero)
    c, joints = paper_core(mappings=(None, geared))
    positions = [joints[0].increments(0.3) + offsets[0], joints[1].increments(1.2) + offsets[1]]
    velocities = offsets[2:]
    fb = feedback(positions, velocities)
    c.enable()
    c.cycle(fb)
    assert c.mode == Mode.HOLD
    c.start_trial(TrialPlan(1, (kp, kp), (10.0, 10.0), 0.0, (0.0, 0.0), (0.0, 0.0)))
    out = c.cycle(fb)
    assert c.mode == Mode.TRIAL and out.k == 0
    lay = Layout(2, 2)
    row = c.trace[0]
    for j, jm in enumerate(joints):
        assert row[lay.columns("q")][j] == jm.position(positions[j])
        assert row[lay.columns("qd")][j] == jm.velocity(velocities[j])
        tau = float(row[lay.columns("tau")][j])
        assert out.permille[j] == jm.permille(tau)
        assert row[lay.columns("tau_applied")][j] == jm.torque(out.permille[j])


@pytest.mark.parametrize(
    ("supervision", "q", "qd", "reason", "kind"),
    [
        (Supervision(max_task_error=0.01), (0.3, 1.2), (0.0, 0.0), "task error 0.", FaultKind.DIVERGENCE),
        (
            Supervision(max_joint_speed=1.0),
            (0.3, 1.2),
            (0.0, 1.5),
            "joint speed 1.5 rad/s at sample 0",
            FaultKind.DIVERGENCE,
        ),
        (
            Supervision(velocity_limits=(9.0, 1.0)),
            (0.3, 1.2),
            (0.0, 1.5),
            "joint 2 at 1.500 rad/s: beyond its speed limit 1 rad/s",
            FaultKind.LIMIT,
        ),
        (
            Supervision(position_limits=((-1.0, 1.0), (-2.0, 1.25)), stop_time=0.1),
            (0.3, 1.2),
            (0.0, 1.0),
            "joint 2 at 1.2000 rad, 1.000 rad/s: would leave its limits [-2, 1.25] rad within 0.1 s",
            FaultKind.LIMIT,
        ),
    ],
)
def test_a_trial_stops_for_the_first_check_it_fails_and_says_why(supervision, q, qd, reason, kind):
    c, joints = paper_core(supervision)
    fb = feedback(
        [jm.increments(x) for jm, x in zip(joints, q, strict=True)],
        [jm.velocity_increments(v) for jm, v in zip(joints, qd, strict=True)],
    )
    c.enable()
    c.cycle(feedback([jm.increments(x) for jm, x in zip(joints, q, strict=True)], [0, 0]))
    c.start_trial(TrialPlan(1, (100.0, 100.0), (10.0, 10.0), 0.0, (0.0, 0.0), (0.0, 0.0)))
    out = c.cycle(fb)
    assert out.finished is not None and out.finished.aborted
    assert reason in out.finished.reason and out.finished.fault == kind
    assert out.permille == (0, 0) and out.controlwords == (0x02, 0x02)  # quick stop, no torque
    assert c.trace[0, Layout(2, 2).columns("tau_applied")].tolist() == [0.0, 0.0]


def test_a_non_finite_command_stops_the_trial():
    c, joints = paper_core()
    fb = feedback([jm.increments(x) for jm, x in zip(joints, (0.3, 1.2), strict=True)], [0, 0])
    c.enable()
    c.cycle(fb)
    c.start_trial(TrialPlan(1, (100.0, 100.0), (10.0, 10.0), 0.0, (0.0, 0.0), (0.0, 0.0)))
    c.H[0, 0] = math.nan
    out = c.cycle(fb)
    assert out.finished is not None and out.finished.reason == "non-finite command at sample 0"
