"""A controller and an emulator in one process on a virtual bus, run iteration by iteration."""

from __future__ import annotations

import itertools

import numpy as np
from msgspec.structs import replace

from rig import messages as m
from rig.arm.model import arm_model
from rig.config import Scenario
from rig.controller.core import HoldGains
from rig.controller.options import ControllerOptions
from rig.controller.process import ControllerProcess
from rig.drive.transport import open_bus
from rig.offline.simulate import controllers, initial_state, simulate
from rig.plant_emulator.options import EmulatorOptions
from rig.plant_emulator.process import EmulatorProcess
from rig.scenario import bus_kind, conditions
from rig.supervisor import report
from rig.supervisor.run import configure
from rig.vocabulary import Mode, Timing

_names = itertools.count()


def with_joints(scenario: Scenario, **fields: tuple) -> Scenario:
    """The scenario with these fields of its joint records set, one value per joint each."""
    joints = tuple(replace(j, **{k: v[i] for k, v in fields.items()}) for i, j in enumerate(scenario.joints))
    return replace(scenario, joints=joints)


def mirrored(scenario: Scenario, last: int, delay: int = 1) -> Scenario:
    """The offline twin of the rig: the actuation delay, quantisation and saturation on."""
    return replace(
        scenario,
        sim=replace(scenario.sim, delay=delay, quantise=True, saturate=True),
        iterations=replace(scenario.iterations, last=last, report=(1,)),
    )


class OneProcessRig:
    def __init__(
        self,
        scenario: Scenario,
        timing: Timing = Timing.CIA402,
        tpdo_timeout: float = 0.5,
        exact: bool = True,
    ):
        """tpdo_timeout: how long a lockstep cycle waits for its TPDOs. Long for exact comparisons
        (a late thread switch must not count as a lost frame); short where frames are dropped on
        purpose. exact=False: the realtime tolerance of missing TPDOs (supervision tests)."""
        name = f"rig{next(_names)}"
        self.scenario = scenario
        # a virtual bus for each bus the joints name: the emulator's end and the controller's,
        # classical CAN, or CAN FD where the scenario's [bus] says so (every bus has its rates)
        layout = scenario.bus_layout()
        kind = bus_kind(scenario)
        ends = {
            b: (open_bus(f"virtual:{name}-{b}", fd=kind.fd), open_bus(f"virtual:{name}-{b}", fd=kind.fd))
            for b in layout.names
        }
        self.buses = [bus for pair in ends.values() for bus in pair]
        self.emulator = EmulatorProcess(
            scenario,
            {b: pair[0] for b, pair in ends.items()},
            EmulatorOptions(timing=timing.value, listen_first=0.0),
        )
        self.thread, self.stop = self.emulator.start()
        # the drives' master-heartbeat watchdog is wall time: long, so that a loaded host (one Python
        # process runs both sides here) cannot fault a lockstep trial that is otherwise exact
        options = ControllerOptions(
            nodes=scenario.nodes,
            buses=layout.joint_buses(),
            tpdo_timeout=tpdo_timeout,
            lockstep_exact=exact,
            consumer_heartbeat_ms=5000,
            wait_for_drives=0.0,
        )
        arm = arm_model(scenario)
        self.controller = ControllerProcess(
            {b: pair[1] for b, pair in ends.items()},
            options,
            kinematics=arm.kinematics,
            posture=arm.posture(arm.seed()),
            period=scenario.sim.period,
            joints=scenario.joint_settings(),
            hold=HoldGains.for_scenario(scenario),
            frame_format=kind.frame_format,
        )
        self.controller.bring_up()
        reply = self.controller.command(configure(scenario))
        assert reply.ok, reply.error

    def run_iteration(self, controller_name: str, i: int) -> np.ndarray:
        """Reset the arm, apply iteration i's conditions, run the trial; the trace."""
        s = self.scenario
        payload, dist, fric = conditions(s, i)
        assert self.emulator.request(
            m.encode(m.SetScenario(payload=payload, disturbance=dist, friction=fric))
        ).ok
        q = [float(x) for x in initial_state(s)]
        n = s.n
        assert self.emulator.request(m.encode(m.Reset(q=tuple(q[:n]), qd=tuple(q[n:])))).ok
        rc = controllers(s, [controller_name])[0]
        kp, kd = rc.gains(i, s.gains)
        alpha, lp, ld = rc.learning_gains(i, s.gains)
        reply = self.controller.command(
            m.StartIteration(iteration=i, kp=kp, kd=kd, alpha=alpha, lp=lp, ld=ld, lead=rc.lead)
        )
        assert reply.ok, reply.error
        core = self.controller.core
        while core.mode == Mode.TRIAL:
            self.controller.step_lockstep()
        return core.trace.copy()

    def close(self):
        self.stop.set()
        self.thread.join(5)
        for b in self.buses:
            b.shutdown()


def equal_per_sample(path, traces: np.ndarray) -> None:
    """Every sample of the run's file (the last attempt at each iteration) equals the offline
    trace's row (traces: iteration x sample x channel, rig.control.trace's layout), bit for bit."""
    from rig.control.trace import Layout

    data = report.read(path)
    assert data.error is None, data.error
    first = min(data.samples)
    assert sorted(data.samples) == list(range(first, first + len(traces)))
    for i, samples in data.samples.items():
        trace = traces[i - first]
        assert sorted(s.k for s in samples) == list(range(len(trace))), i
        for s in samples:
            row = trace[s.k]
            lay = Layout(len(s.q), len(s.e))
            for name in ("q", "qd", "x", "e", "ed", "F", "tau"):
                got = tuple(getattr(s, name))
                want = tuple(float(v) for v in row[lay.columns(name)])
                assert got == want, (i, s.k, name, got, want)


def lockstep_equals_sim(
    scenario: Scenario, last: int, timing: Timing = Timing.CIA402, delay: int = 1
) -> dict:
    """The rig in one process (OneProcessRig) runs AILC's iterations 0..last of the scenario's
    offline twin: every trace equals the simulator's, bit for bit, with every TPDO on time on
    every bus. Returns the emulator's counters."""
    twin = mirrored(scenario, last, delay)
    ref = simulate(twin, controllers(twin, ["AILC"])[0], keep_traces=True)
    rig = OneProcessRig(twin, timing)
    try:
        for j, i in enumerate(range(0, last + 1)):
            got = rig.run_iteration("AILC", i)
            s = rig.controller.summaries[-1]
            assert not s.aborted and s.samples == twin.samples, s.reason
            # exact: the same kernels in the same order, every column of every sample
            assert np.array_equal(got, ref.traces[j]), f"iteration {i}: the rig's trace differs"
            it = ref.at(i)
            assert (s.max_e, s.max_F, s.max_tau) == (it.max_e, it.max_F, it.max_tau)
            assert s.timing.cycles == twin.samples and s.timing.missed_tpdo == 0
            names = list(twin.bus_layout().names)
            assert [b.bus for b in s.timing.buses] == (names if len(names) > 1 else [])
            assert all(b.missed_tpdo == 0 for b in s.timing.buses)
        return rig.emulator.core.counters()
    finally:
        rig.close()


def emulator_status(**fields: object) -> m.EmulatorStatus:
    """An emulator's status with nothing to report, but for `fields`."""
    timing = m.EmulatorTiming(0, 0, 0.0, 0.0, 0.0, 0.0, [], "none", "")
    idle = m.EmulatorStatus(
        rig_time=0.0, clock="lockstep", timing="cia402", t=0.0, k=0, syncs=0, payload=0.0,
        disturbance=False, friction=False, drives=[], rejected=[], emcy=[], frames_in=0,
        frames_out=0, loop_timing=timing,
    )  # fmt: skip
    return replace(idle, **fields)
