"""Joint mapping: gear ratio, direction, zero offset and torque, from drive units to joint units
and back (rig/drive/mapping.py), in the controller, the emulated drives and the simulator."""

import math

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from rig.control import trace as tr
from rig.drive.device import EmulatedDrive, JointSample
from rig.drive.mapping import JointMapping, JointSettings, MappingError, gear_fraction, resolve
from rig.drive.master import DriveError
from rig.drive.od import POLARITY_POSITION, DriveSettings, ObjectDictionary
from rig.offline.simulate import controllers, simulate
from rig.units import increments_to_rad, permille_to_torque, rad_to_increments, torque_to_permille
from tests.rig_helpers import OneProcessRig, mirrored, with_joints
from tests.test_controller_rig import bring_up_against

E = tr.Layout(2, 2).columns("e")

finite = st.floats(-1e3, 1e3, allow_nan=False)
i32 = st.integers(-(2**31), 2**31 - 1)


@settings(deadline=None)  # the first call compiles numba kernels
@given(i32, i32, finite, st.integers(-32767, 32767), st.sampled_from([4096, 1 << 20, 10_000]))
def test_the_default_mapping_is_the_plain_conversion_bit_for_bit(pos, vel, tau, pm, inc):
    m = JointMapping(inc, 100.0, 32767)
    assert m.position(pos) == increments_to_rad(pos, inc)
    assert m.velocity(vel) == increments_to_rad(vel, inc)
    assert m.permille(tau) == torque_to_permille(tau, 100.0, 32767)
    assert m.torque(pm) == permille_to_torque(pm, 100.0)
    assert m.increments(tau) == rad_to_increments(tau, inc)


@settings(deadline=None)
@given(st.floats(allow_nan=False, allow_infinity=False), st.sampled_from([1.0, 100.0, 13.7]))
@example(1e300, 100.0)
@example(-1.7976931348623157e308, 1.0)  # x overflows to -inf
@example(0.49999999999999994, 1000.0)  # half a per mille, less an ulp
def test_a_torque_becomes_per_mille_rounded_then_clamped_and_never_wraps(tau, rated):
    """The drive's rule, worked in Python's exact integers: round half away from zero, then
    clamp to +-max. A torque of 1e300 N m gave -1000 per mille once (the rounding overflowed)."""
    x = tau / rated * 1000.0  # may overflow to an infinity, which clamps like any huge torque
    rounded = (math.floor(x + 0.5) if x >= 0 else -math.floor(-x + 0.5)) if math.isfinite(x) else x
    for limit in (1000, 32767):
        assert torque_to_permille(tau, rated, float(limit)) == max(-limit, min(limit, rounded))


@settings(deadline=None)
@given(
    st.floats(-10, 10),
    st.floats(-50, 50),
    st.sampled_from([1, -1]),
    st.integers(-(10**6), 10**6),
    st.sampled_from([1.0, 50.0, 100.0, 160.0, 3969 / 289]),
)
def test_drive_and_controller_sides_invert_each_other(q, qd, direction, offset, gear):
    m = JointMapping(1 << 16, 2.5, 3000, gear, direction, offset, 0.9)
    step = 2 * math.pi / m.increments_per_joint_rev
    assert abs(m.position(m.increments(q)) - q) <= step / 2 * (1 + 1e-9)
    assert abs(m.velocity(m.velocity_increments(qd)) - qd) <= step / 2 * (1 + 1e-9)
    assert m.position(offset) == 0.0
    # a positive joint torque is a motor torque of the joint's sign, to half a per mille
    # (2.5 N m x gear x 0.9 per 1000), and the drive's limit is 3000 per mille of the motor's
    tau = 0.37 * 3.0 * m.joint_rated_torque
    assert m.torque(m.permille(tau)) == pytest.approx(tau, abs=m.joint_rated_torque / 2000 * (1 + 1e-9))
    assert np.sign(m.permille(tau)) == direction
    assert m.permille(10 * tau) == 3000 * direction


def test_resolve_names_what_disagrees():
    ok = resolve(JointSettings(gear_ratio=None), 4096, 1, 1500, 2000, (100, 1))
    assert (ok.gear_ratio, ok.joint_rated_torque) == (100.0, 150.0)
    assert resolve(JointSettings(gear_ratio=50.0), 4096, 1, 1500, 2000, None).gear_ratio == 50.0
    with pytest.raises(
        MappingError, match=r"gear ratio 0x6091 is 100:1 \(100\) but drives.gear_ratio\[1\] is 50"
    ):
        resolve(JointSettings(gear_ratio=50.0), 4096, 1, 1500, 2000, (100, 1), "drives.gear_ratio[1]")
    with pytest.raises(
        MappingError, match=r'drives.gear_ratio is "drive" but the drive has no gear ratio 0x6091'
    ):
        resolve(JointSettings(gear_ratio=None), 4096, 1, 1500, 2000, None)
    with pytest.raises(MappingError, match=r"unusable settings: encoder 0 increments"):
        resolve(JointSettings(), 0, 1, 1500, 2000, None)
    assert resolve(
        JointSettings(gear_ratio=3969 / 289), 4096, 1, 1, 1, gear_fraction(3969 / 289)
    ).gear_ratio == (3969 / 289)
    for bad in ({"direction": 0}, {"gear_ratio": -1.0}, {"efficiency": 1.5}):
        with pytest.raises(MappingError):
            JointMapping(4096, 1.0, 1000, **bad)


def test_the_emulated_drive_reports_a_geared_inverted_offset_motor():
    s = DriveSettings(
        encoder_increments=4096,
        gear_motor_revolutions=100,
        direction=-1,
        zero_offset=5000,
        rated_torque_mNm=2000,
        efficiency=0.5,
    )
    d = EmulatedDrive(1, s)
    assert (d.od[0x6091, 1], d.od[0x6091, 2]) == (100, 1)
    position, velocity = d.observe(JointSample(math.pi / 2, 1.0))
    assert position == 5000 - 100 * 1024 and d.od[0x6064] == position  # a quarter joint turn, 25 motor turns
    assert velocity == round(-100 * 4096 / (2 * math.pi))
    d.od[0x607E] = POLARITY_POSITION  # the drive's own inversion comes on top (as a master would set it)
    d._remap()
    assert d.observe(JointSample(math.pi / 2, 0.0))[0] == 5000 + 100 * 1024


def geared(scenario):
    """Gear 100:1 (a 1 N m motor: the same 100 N m per 1000 per mille at the joint), both motors
    mounted the other way round, encoders with their own zero."""
    return with_joints(
        scenario,
        gear_ratio=(100.0, 100.0),
        rated_torque=(1.0, 1.0),
        direction=(-1, -1),
        zero_offset=(123_456, -98_765),
    )


def test_a_geared_inverted_offset_rig_gives_the_direct_rigs_numbers(paper):
    """Lockstep: the geared rig equals the simulator of the geared rig exactly, and the direct
    one within the finer position quantisation the gear brings (100x more increments per joint
    revolution): per iteration, max |e| within a few increments of the direct encoder."""
    last = 2
    direct = mirrored(paper, last)
    twin = geared(direct)
    ref_direct = simulate(direct, controllers(direct, ["AILC"])[0], keep_traces=True)
    ref_geared = simulate(twin, controllers(twin, ["AILC"])[0], keep_traces=True)
    # one direct increment at the hand, at full reach
    increment = 2 * math.pi / paper.joints[0].encoder_increments * sum(paper.arm.link_lengths)
    rig = OneProcessRig(twin)
    try:
        assert [d.mapping.gear_ratio for d in rig.controller.drives] == [100.0, 100.0]
        for j, i in enumerate(range(0, last + 1)):
            got = rig.run_iteration("AILC", i)
            e = got[:, E]
            assert np.array_equal(got, ref_geared.traces[j]), f"iteration {i}: geared rig vs geared simulator"
            s = rig.controller.summaries[-1]
            assert not s.aborted and s.samples == twin.samples
            direct_e = ref_direct.at(i).max_e
            for axis in (0, 1):
                assert s.max_e[axis] == pytest.approx(direct_e[axis], abs=4 * increment), (i, axis)
            # and the numbers did change: the mapping is in the path, not bypassed
            assert np.abs(e - ref_direct.traces[j][:, E]).max() > 0
    finally:
        rig.close()


def test_the_default_mapping_leaves_the_simulator_unchanged(paper):
    """drives.gear_ratio 1 (and the rest at their defaults) is the drive's own units."""
    twin = mirrored(paper, 1)
    explicit = with_joints(twin, gear_ratio=(1.0, 1.0), efficiency=(1.0, 1.0))
    a = simulate(twin, controllers(twin, ["AILC"])[0], keep_traces=True)
    b = simulate(explicit, controllers(explicit, ["AILC"])[0], keep_traces=True)
    assert all(np.array_equal(x, y) for x, y in zip(a.traces, b.traces, strict=True))


def test_a_mismatched_gear_ratio_stops_the_bring_up(paper):
    """The controller configured for 100:1, the drives 1:1: a named error, before any torque."""
    wrong = (JointSettings(gear_ratio=100.0), JointSettings())
    with pytest.raises(
        DriveError, match=r"node 1: gear ratio 0x6091 is 1:1 \(1\) but joints\[0\].gear_ratio is 100"
    ):
        bring_up_against(paper, lambda e: None, joints=wrong)
    with pytest.raises(
        DriveError, match=r'node 2: joints\[1\].gear_ratio is "drive" but the drive has no gear'
    ):

        def no_gear_object(e):
            d = e.core.drives[1]
            d.od = ObjectDictionary(tuple(o for o in d.od.objects if o.index != 0x6091), dict(d.od.values))

        bring_up_against(paper, no_gear_object, joints=(JointSettings(), JointSettings(gear_ratio=None)))
