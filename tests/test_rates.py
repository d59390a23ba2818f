"""Cycle rates other than 1 kHz (sim.period 2, 4 and 10 ms): the law's gains stay per second, the
learning memory per sample, the drives' windows follow the period, a lockstep rig equals the
simulator at each rate, and a period that cannot work is refused in one line."""

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from rig.cli.common import buses_fit
from rig.config import load
from rig.control.trace import Layout
from rig.drive import sync
from rig.drive.emcy import ErrorCode
from rig.drive.objects import Obj
from rig.errors import ScenarioError
from rig.offline.simulate import controllers, simulate
from rig.scenario import drive_settings, period_refusal
from rig.vocabulary import Clock
from tests.conftest import PAPER
from tests.drive_helpers import ScriptedMaster
from tests.rig_helpers import OneProcessRig, mirrored

PERIODS = (0.002, 0.004, 0.01)
CAPPED_30 = ("gains.schedule.kp_max=[30.0, 30.0]", "gains.schedule.kd_max=[30.0, 30.0]")


def at(period: float, *overrides: str):
    return load(PAPER, [f"sim.period={period}", *overrides])


def run(scenario, name="AILC"):
    return simulate(scenario, controllers(scenario, [name])[0], keep_traces=True)


@pytest.mark.parametrize("period", PERIODS)
def test_the_memory_holds_one_force_per_sample_and_learns_without_the_period(period):
    """H^1[k] = alpha (K_p e^0[k] + K_d e'^0[k]): no factor of the period anywhere (eq. 6 is per
    sample), and the trial has duration / period + 1 samples."""
    s = at(period, "iterations.last=1", "iterations.report=[1]")
    r = run(s)
    n = round(s.trial.duration / period) + 1
    assert s.samples == n and r.traces.shape[1] == n
    lay = Layout(s.n, s.m)
    t0, t1 = r.traces[0], r.traces[1]
    rc = controllers(s, ["AILC"])[0]
    alpha, lp, ld = rc.learning_gains(0, s.gains)
    learned = alpha * (np.array(lp) * t0[:, lay.columns("e")] + np.array(ld) * t0[:, lay.columns("ed")])
    kp, kd = rc.gains(1, s.gains)
    # iteration 1's force less its own feedback is the memory it ran with
    h1 = t1[:, lay.columns("F")] - (
        np.array(kp) * t1[:, lay.columns("e")] + np.array(kd) * t1[:, lay.columns("ed")]
    )
    assert np.allclose(h1, learned, rtol=0, atol=1e-9 * np.abs(learned).max())


def test_the_gains_are_per_second_so_a_slower_loop_tracks_about_as_well():
    """The same K^0 sampled 1x, 2x, 4x and 10x slower: iteration 0's tracking is within 2 % of
    the 1 kHz one. A gain scaled by the period would change it tenfold."""
    ref = run(load(PAPER, ["iterations.last=1", "iterations.report=[1]"]), "ILC").at(0)
    for period in PERIODS:
        got = run(at(period, "iterations.last=1", "iterations.report=[1]"), "ILC").at(0)
        assert np.allclose(got.max_e, ref.max_e, rtol=0.02), (period, got.max_e, ref.max_e)
        assert np.allclose(got.rms_e, ref.rms_e, rtol=0.02), (period, got.rms_e, ref.rms_e)


def test_ailc_at_500_hz_converges():
    """The paper's scenario at 2 ms: max |e| in the last iteration at most a tenth of iteration 0's."""
    r = run(at(0.002))
    first, last = r.at(0), r.at(r.scenario.iterations.last)
    assert last.status == "completed"
    assert all(b <= a / 10 for a, b in zip(first.max_e, last.max_e, strict=True)), (first.max_e, last.max_e)


@pytest.mark.parametrize("period,cap", [(0.004, 150.0), (0.01, 45.0)])
def test_at_250_and_100_hz_ailc_converges_with_its_gains_capped_where_the_sampled_loop_holds(period, cap):
    """The paper's schedule grows K_d past what a loop sampled this slowly holds (about
    2 Lambda_min / T: 200 at 4 ms, 80 at 10 ms for its arm), and diverges there; capped below
    it, AILC converges as at 1 kHz."""
    assert run(at(period)).at(15).status != "completed"
    capped = at(period, f"gains.schedule.kp_max=[{cap}, {cap}]", f"gains.schedule.kd_max=[{cap}, {cap}]")
    r = run(capped)
    first, last = r.at(0), r.at(15)
    assert last.status == "completed"
    assert all(b <= a / 10 for a, b in zip(first.max_e, last.max_e, strict=True)), (first.max_e, last.max_e)


@pytest.mark.parametrize("period", PERIODS)
def test_the_drives_sync_loss_window_is_their_periods_of_0x1006(period):
    """The emulated drives take 0x1006 from the period, and fault after drives.sync_loss_periods
    of it without SYNC, not after 10 ms."""
    s = at(period)
    settings = drive_settings(s, period)
    assert {d.cycle_period_us for d in settings} == {round(period * 1e6)}
    m = ScriptedMaster(clock=Clock.REALTIME, period=period, drives=settings)
    m.bring_up()
    for _ in range(3):
        m.cycle((100, 100))
    window = s.drives.sync_loss_periods * period
    assert [f for f in m.tick(window * 0.95) if 0x81 <= f.can_id <= 0xFF] == []
    out = m.tick(window * 0.1)
    emcys = [f for f in out if 0x81 <= f.can_id <= 0xFF]
    assert sorted((f.can_id - 0x80, int.from_bytes(f.data[:2], "little")) for f in emcys) == [
        (1, ErrorCode.SYNC_LOST),
        (2, ErrorCode.SYNC_LOST),
    ]


# at 10 ms the drives' period of delay leaves the loop stable only below about K_d = 40: capped
@pytest.mark.parametrize("period,capped", [(0.002, ()), (0.004, ()), (0.01, CAPPED_30)])
def test_a_lockstep_rig_equals_the_simulator_at_each_rate(period, capped):
    """Bring-up writes the period to the drives' 0x1006, and every column of every sample of
    iterations 0 and 1 (the memory learned in between) equals the offline twin's, bit for bit."""
    twin = mirrored(at(period, *capped), last=1)
    ref = run(twin)
    rig = OneProcessRig(twin)
    try:
        assert {d.od[Obj.COMMUNICATION_CYCLE_PERIOD] for d in rig.emulator.core.drives} == {
            round(period * 1e6)
        }
        for j, i in enumerate((0, 1)):
            got = rig.run_iteration("AILC", i)
            s = rig.controller.summaries[-1]
            assert not s.aborted and s.samples == twin.samples, s.reason
            assert np.array_equal(got, ref.traces[j]), f"iteration {i} at {period} s: the rig's trace differs"
            assert s.max_e == ref.at(i).max_e and s.timing.missed_tpdo == 0
    finally:
        rig.close()


def test_windows_kept_in_time_are_counted_in_cycles_of_the_period():
    assert [sync.periods_in(1.0, p) for p in (0.001, 0.002, 0.004, 0.01)] == [1000, 500, 250, 100]
    assert sync.periods_in(0.05, 0.01) == 5 and sync.periods_in(0.001, 0.01) == 1


def test_a_period_of_no_whole_microseconds_is_refused_in_one_line():
    with pytest.raises(ScenarioError, match=r"sim.period 2.5e-06 s is not a whole number of microseconds"):
        load(PAPER, ["sim.period=0.0000025", "trial.duration=0.005"])
    assert load(PAPER, ["sim.period=0.0025"]).sim.period == 0.0025


def test_a_period_the_drives_heartbeat_watchdog_cannot_follow_is_refused_in_realtime():
    """The master beats between cycles: the drives' watchdog (0x1016) must outlast its heartbeat
    period plus one control period. Realtime refuses in one line; lockstep says it."""
    s = at(0.01)
    assert period_refusal(s) is None  # 500 ms against 100 ms + 10 ms
    line = period_refusal(s, heartbeat_ms=100, consumer_heartbeat_ms=110)
    assert line is not None and "0x1016, 110 ms" in line and "sim.period 10 ms" in line
    assert period_refusal(s, heartbeat_ms=100, consumer_heartbeat_ms=111) is None
    assert period_refusal(s, heartbeat_ms=100, consumer_heartbeat_ms=0) is None  # no watchdog
    with pytest.raises(ScenarioError, match="0x1016"):
        buses_fit(s, "realtime", 100, None, 110)
    said = buses_fit(s, "lockstep", 100, None, 110)
    assert any(x.startswith("  (a realtime run would be refused: sim.period 10 ms") for x in said)
    r = subprocess.run(
        [sys.executable, "-m", "rig.cli", "controller", "--no-zenoh", "--clock", "realtime"]
        + ["--can", "virtual:rates", "--set", "sim.period=0.01", "--consumer-heartbeat-ms", "110"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert "0x1016, 110 ms" in line, line


@pytest.mark.parametrize("period", PERIODS)
def test_the_bus_lines_print_the_rate(period):
    (said,) = buses_fit(at(period), "realtime")
    assert f"at {1 / period:g} Hz:" in said


def test_the_ur5_fits_one_classical_bus_at_250_hz_and_not_faster():
    """The highest of CYCLE_RATES at which the UR5's six drives fit one 1 Mbit/s bus under 80 %."""
    from rig.drive.budget import CYCLE_RATES, fits
    from rig.scenario import bus_setups

    ur5 = load(PAPER.parent / "ur5.toml")
    (setup,) = bus_setups(ur5)
    fitting = [r for r in CYCLE_RATES if fits(dataclasses.replace(setup, period=1 / r), ur5.bus.load_limit)]
    assert fitting == [250, 100]


def test_rig_up_lockstep_at_250_hz_equals_the_simulator(tmp_path):
    """The three processes at 4 ms: the bus line names 250 Hz, and every logged sample of
    iterations 0 and 1 equals the offline twin's row, to the bit."""
    import time

    from tests.procs import kill_left, loopback_spec, start
    from tests.rig_helpers import equal_per_sample

    port = 41000 + int(time.monotonic_ns() // 1000) % 8000
    path = tmp_path / "r.mcap"
    overrides = ("sim.period=0.004", "iterations.last=1", "iterations.report=[1]")
    p = start(
        "up",
        "--scenario",
        str(PAPER),
        *(a for o in overrides for a in ("--set", o)),
        "--can",
        loopback_spec(),
        "--zenoh-port",
        str(port),
        "--rig-id",
        f"rates{port}",
        "--out",
        str(path),
    )
    try:
        out, _ = p.communicate(timeout=300)
    finally:
        kill_left(p)
    assert p.returncode == 0, out
    assert "classical CAN at 1 Mbit/s at 250 Hz:" in out, out
    twin = mirrored(at(0.004), last=1)
    equal_per_sample(path, run(twin).traces)


def hold_for(scenario, seconds: float):
    """Bring the rig up and hold the start pose for this long (lockstep cycles): the mode it is
    left in and the fastest joint speed measured."""
    rig = OneProcessRig(scenario)
    try:
        c, fastest = rig.controller, 0.0
        for _ in range(round(seconds / scenario.sim.period)):
            c.cycle_once()
            fastest = max(fastest, float(np.abs(c.core.qd).max()))
        return c.core.mode, fastest
    finally:
        rig.close()


def test_at_100_hz_the_hold_gains_tuned_at_1_khz_do_not_hold_the_arm_and_half_of_them_do():
    """The hold PID is per second too: with the drives' period of delay, the default gains
    (tuned at 1 kHz) make the paper's arm ring up at 10 ms until a drive faults; half of them
    ([[joints]] hold) hold it."""
    from rig.vocabulary import Mode

    s = mirrored(at(0.01), last=1)
    mode, fastest = hold_for(s, 1.0)
    assert mode == Mode.STOPPED and fastest > 10.0
    halved = mirrored(
        at(
            0.01,
            "joints[0].hold={kp = 450.0, kd = 45.0, ki = 500.0}",
            "joints[1].hold={kp = 200.0, kd = 20.0, ki = 250.0}",
        ),
        last=1,
    )
    mode, fastest = hold_for(halved, 1.0)
    assert mode == Mode.HOLD and fastest < 5.0
