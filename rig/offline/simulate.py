"""The offline simulator: one scenario, one or several controllers, in one process.

This is the reference the distributed rig is checked against. It turns a
Scenario and a controller into the kernel's arrays (`plan`), runs them
(`simulate`, or `simulate_batch` for sweeps) and hands back per-iteration
results.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from rig.config import ResolvedController, Scenario
from rig.control.trace import NCH, NMET, metric_pairs
from rig.offline import kernel
from rig.offline.kernel import COMPLETED, NOT_RUN
from rig.scenario import (  # noqa: F401  (re-exported: the simulator's API)
    conditions,
    controllers,
    desired_trajectory,
    initial_state,
    plant_for_iteration,
)
from rig.tables.results import IterationResult, Pair, RunResult  # noqa: F401


def trajectory(scenario: Scenario) -> kernel.Trajectory:
    """The desired path on the control grid, with its period."""
    xd, vd = desired_trajectory(scenario)
    return kernel.Trajectory(xd, vd, scenario.sim.period)


def drives(scenario: Scenario) -> kernel.Drives:
    """The drives as the joints see them: rated torque and increments per joint revolution, both
    through the gear (rig/drive/mapping.py), so the simulator quantises as the geared rig does;
    the sim section says which of their effects run."""
    d, sim = scenario.drives, scenario.sim
    gear = [d.emulated_gear_ratio(j) for j in (0, 1)]
    return kernel.Drives(
        rated=np.array([d.rated_torque[j] * gear[j] * d.efficiency[j] for j in (0, 1)], dtype=float),
        max_permille=np.array(d.max_torque_permille, dtype=float),
        increments=np.array([d.encoder_increments[j] * gear[j] for j in (0, 1)], dtype=float),
        delay=sim.delay,
        quantise=sim.quantise,
        saturate=sim.saturate,
    )


def sim_settings(scenario: Scenario) -> kernel.Sim:
    """Integration and divergence limits, from the sim section."""
    sim = scenario.sim
    return kernel.Sim(sim.substeps, sim.integrator == "rk4", sim.max_joint_speed, sim.max_task_error)


@dataclass(frozen=True)
class Plan:
    """The kernel's inputs for one controller on one scenario."""

    iterations: tuple[int, ...]
    plants: np.ndarray  # (n_iter, PLANT_SIZE)
    schedule: kernel.ControlSchedule
    state0: np.ndarray  # (4,)


def plan(scenario: Scenario, controller: ResolvedController) -> Plan:
    its = tuple(scenario.iteration_numbers)
    g = scenario.gains
    kp, kd, alpha, lp, ld = [], [], [], [], []
    for i in its:
        p, d = controller.gains(i, g)
        a, l_p, l_d = controller.learning_gains(i, g)
        kp.append(p)
        kd.append(d)
        alpha.append(a)
        lp.append(l_p)
        ld.append(l_d)
    return Plan(
        iterations=its,
        plants=np.stack([plant_for_iteration(scenario, i) for i in its]),
        schedule=kernel.ControlSchedule(
            kp=np.array(kp),
            kd=np.array(kd),
            alpha=np.array(alpha),
            lp=np.array(lp),
            ld=np.array(ld),
            lead=np.full(len(its), controller.lead, dtype=np.int64),
        ),
        state0=initial_state(scenario),
    )


def _results(scenario: Scenario, pl: Plan, metrics: np.ndarray, status: np.ndarray) -> list[IterationResult]:
    out = []
    period = scenario.sim.period
    kp, kd = pl.schedule.kp, pl.schedule.kd
    for j, i in enumerate(pl.iterations):
        s = int(status[j])
        label = "completed" if s == COMPLETED else "not run" if s == NOT_RUN else "diverged"
        out.append(
            IterationResult(
                iteration=i,
                kp=(float(kp[j, 0]), float(kp[j, 1])),
                kd=(float(kd[j, 0]), float(kd[j, 1])),
                payload=conditions(scenario, i)[0],
                disturbance=conditions(scenario, i)[1],
                status=label,
                diverged_at=s * period if s >= 0 else None,
                **metric_pairs(metrics[j]),
            )
        )
    return out


def simulate(scenario: Scenario, controller: ResolvedController, keep_traces: bool = False) -> RunResult:
    """Run all iterations of one controller on the scenario."""
    pl = plan(scenario, controller)
    n_iter, n = len(pl.iterations), scenario.samples
    traces = np.zeros((n_iter if keep_traces else 1, n, NCH))
    metrics = np.zeros((n_iter, NMET))
    status = np.full(n_iter, NOT_RUN, dtype=np.int64)
    kernel.run_iterations(
        pl.plants, pl.schedule, pl.state0, trajectory(scenario), drives(scenario), sim_settings(scenario),
        traces, metrics, status,
    )  # fmt: skip
    return RunResult(
        scenario,
        controller,
        _results(scenario, pl, metrics, status),
        traces if keep_traces else None,
    )


def simulate_batch(
    cases: Sequence[tuple[Scenario, ResolvedController]],
) -> list[list[IterationResult]]:
    """Many (scenario, controller) cases at once, in parallel over the cores.

    The cases may differ in anything that lives in the plan (arm, payload,
    disturbance, friction, initial state, gains, schedule, learning) but must
    share the control grid, trajectory, iteration count and sim settings.
    """
    if not cases:
        return []
    ref = cases[0][0]
    for s, _ in cases[1:]:
        for what, a, b in (
            ("sim", s.sim, ref.sim),
            ("trial", s.trial, ref.trial),
            ("drives", s.drives, ref.drives),
            ("iterations", s.iteration_numbers, ref.iteration_numbers),
        ):
            if a != b:
                raise ValueError(f"batch cases must share `{what}`: {s.name!r} differs from {ref.name!r}")
    plans = [plan(s, c) for s, c in cases]
    S, n_iter = len(plans), len(plans[0].iterations)
    metrics = np.zeros((S, n_iter, NMET))
    status = np.full((S, n_iter), NOT_RUN, dtype=np.int64)
    by_field = zip(*(p.schedule for p in plans), strict=True)
    schedules = kernel.ControlSchedule(*(np.stack(field) for field in by_field))
    kernel.run_batch(
        np.stack([p.plants for p in plans]), schedules, np.stack([p.state0 for p in plans]),
        trajectory(ref), drives(ref), sim_settings(ref),
        metrics, status,
    )  # fmt: skip
    return [
        _results(s, p, metrics[j], status[j]) for j, ((s, _), p) in enumerate(zip(cases, plans, strict=True))
    ]
