"""The arm kernels' cost per call, for the paper's arm and the shipped URDF arms: prints
figures, asserts nothing.

    .venv/bin/python bench/bench_arm.py [--base 0f60178] [--rounds 3]

1. Forward dynamics, one call inside compiled code (the emulator's and the simulator's inner
   cost), beside Pinocchio's ABA called from Python (its C++ plus the binding's overhead, the
   overhead measured on its cheapest call and shown apart). Aim for 6 joints: <= 3 us.
2. The cycle path as the processes call it from Python: the emulator's physics step
   (physics_step: RK4, four forward dynamics) and the controller's law (control_cycle).
3. An offline 16-iteration run of one controller (rig sim's kernel). Aim for the UR5: <= 1 s.
4. The emulator core's work for one SYNC (the physics over the period, every drive's TPDOs, and
   the drives' RPDOs), without the bus I/O around it. Aim for 6 joints: <= 100 us.
5. With --base COMMIT: the paper arm's law and step, as the processes call them, at that commit
   (a git worktree in a temporary folder) and here, alternated --rounds times in this run; and
   the UR5's figures of 1-3 where that commit has the URDF arms.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

SCENARIOS = ("paper", "puma560-3", "ur5")


def per_call(fn, n: int) -> float:
    """Microseconds per call, the median of five batches of n."""
    fn()
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        times.append((time.perf_counter() - t0) / n * 1e6)
    return statistics.median(times)


def kernels(name: str) -> dict[str, float]:
    import numpy as np
    from numba import njit

    from rig.arm import kernels as k
    from rig.arm.kinematics import arm_buffers, no_posture, workspace
    from rig.arm.model import arm_model
    from rig.config import load
    from rig.control.trace import Layout, control_cycle
    from rig.offline.simulate import controllers, simulate

    s = load(ROOT / "scenarios" / f"{name}.toml")
    arm = arm_model(s)
    kin, n, m = arm.kinematics, arm.n, arm.m
    plant = arm.plant(s.payload.mass, True, True)
    ws = workspace(n, m)
    rng = np.random.default_rng(1)
    q, qd, tau, qdd = arm.seed() + 0.1, rng.uniform(-1, 1, n), rng.uniform(-5, 5, n), np.zeros(n)

    # the arrays as arguments: a closure would freeze them as read-only constants
    @njit
    def many(count, kin, plant, q, qd, tau, qdd, frames, dyn):  # type: ignore[no-untyped-def]
        for _ in range(count):
            k.forward_dynamics(kin, plant, 0.3, q, qd, tau, qdd, frames, dyn)

    args = (kin, plant, q, qd, tau, qdd, ws.frames, ws.dyn)
    many(1, *args)
    reps = 200_000
    t0 = time.perf_counter()
    many(reps, *args)
    fd = (time.perf_counter() - t0) / reps * 1e6
    f, i = arm_buffers(kin, no_posture(n))
    state = np.concatenate([q, qd])
    physics = per_call(lambda: k.physics_step(f, i, ws.buf, plant, 0.0, state, tau, 0.001, 1, True), 5000)
    lay = Layout(n, m)
    traj = np.zeros((4, m))
    gains = np.concatenate([np.ones(2 * m), np.eye(3).ravel()])
    trace = np.zeros((4, lay.channels))
    law = per_call(lambda: control_cycle(f, i, ws.buf, gains, traj, traj, traj, trace, state, 1), 5000)
    c = controllers(s, ["AILC"])[0]
    simulate(s, c)
    t0 = time.perf_counter()
    simulate(s, c)
    run = time.perf_counter() - t0
    return {
        "fd_us": fd,
        "physics_step_us": physics,
        "control_cycle_us": law,
        "offline_run_s": run,
        "emulator_sync_us": emulator_sync(name),
        "n": n,
        "m": m,
    }


def emulator_sync(name: str) -> float:
    """The emulator core's work for one SYNC, in lockstep with the CiA 402 timing the rig runs:
    every bus's SYNC (the physics step over the period with the scenario's substeps, then each
    drive's latch and TPDO1 and TPDO2), the drives' time-driven duties, and each drive's RPDO1.
    The frames arrive as Frame objects: the bus I/O around them is not counted."""
    from rig.arm.model import arm_model
    from rig.config import load
    from rig.drive import nmt, pdo, sdo, sync
    from rig.drive.cia402 import Command
    from rig.drive.od import DataType, pack
    from rig.plant_emulator.core import PlantEmulator
    from rig.plant_emulator.process import emulator_config
    from rig.scenario import conditions, initial_state
    from rig.vocabulary import Clock, Timing

    s = load(ROOT / "scenarios" / f"{name}.toml")
    arm = arm_model(s)
    core = PlantEmulator(
        emulator_config(s, arm, Clock.LOCKSTEP, Timing.CIA402),
        arm.plant(*conditions(s, s.first_iteration)),
        initial_state(s),
    )
    nodes = core.config.node_ids
    bus_of = core.drive_bus
    buses = range(core.config.bus_count)
    now = 0.0
    core.boot_on_buses(now)
    for b, n in zip(bus_of, nodes, strict=True):
        core.receive(b, sdo.download_request(n, 0x6060, 0, pack(DataType.INTEGER8, 10)), now)
    for b in buses:
        core.receive(b, nmt.encode_command(nmt.NmtCommand.START, 0), now)
    for cw in (Command.SHUTDOWN, Command.SWITCH_ON, Command.ENABLE_OPERATION):
        for b, n in zip(bus_of, nodes, strict=True):
            core.receive(b, pdo.encode_rpdo1(n, cw, 0), now)
    rpdos = [
        (b, pdo.encode_rpdo1(n, Command.ENABLE_OPERATION, 0)) for b, n in zip(bus_of, nodes, strict=True)
    ]
    period = s.sim.period
    clock = {"now": now, "counter": 0}

    def one_sync() -> None:
        clock["now"] += period
        clock["counter"] = sync.next_counter(clock["counter"])
        t, frame = clock["now"], sync.encode(clock["counter"])
        sent = 0
        for b in buses:
            sent += len(core.receive(b, frame, t))
        core.tick_buses(t)
        for b, f in rpdos:
            core.receive(b, f, t)
        assert sent == 2 * len(nodes), sent  # every drive answered with TPDO1 and TPDO2

    return per_call(one_sync, 2000)


def pinocchio(name: str) -> dict[str, float] | None:
    try:
        import pinocchio as pin
    except ImportError:
        return None
    import numpy as np

    urdf = {"puma560-3": "puma560-3", "ur5": "ur5"}.get(name)
    if urdf is None:
        return None
    model = pin.buildModelFromUrdf(str(ROOT / "arms" / f"{urdf}.urdf"))
    data = model.createData()
    q, v, tau = pin.neutral(model) + 0.1, np.full(model.nv, 0.3), np.ones(model.nv)
    aba = per_call(lambda: pin.aba(model, data, q, v, tau), 20000)
    binding = per_call(lambda: pin.neutral(model), 20000)
    return {"aba_us": aba, "binding_us": binding}


def paper_cycle() -> dict[str, float]:
    """The paper arm's law and step as the processes call them, in whichever tree is imported
    (this one, or a base commit's when run with --as-base)."""
    import numpy as np

    try:  # this tree
        from rig.arm.kernels import physics_step
        from rig.arm.kinematics import arm_buffers, no_posture, planar2_kinematics, workspace
        from rig.arm.plant import planar2_vector
        from rig.control.trace import control_cycle

        kin = planar2_kinematics((1.0, 1.0))
        f, i = arm_buffers(kin, no_posture(2))
        ws = workspace(2, 2)
        plant = planar2_vector((1.0, 1.0), (1.66, 0.42, 0.63, 3.75, 1.25), 9.8)
        state, tau = np.array([0.1, 1.2, 0.3, -0.2]), np.array([1.0, 2.0])
        traj, trace = np.ones((4, 2)), np.zeros((4, 16))
        gains = np.concatenate([np.ones(4), np.eye(3).ravel()])
        law = per_call(lambda: control_cycle(f, i, ws.buf, gains, traj, traj, traj, trace, state, 1), 20000)
        step = per_call(lambda: physics_step(f, i, ws.buf, plant, 0.0, state, tau, 0.001, 1, True), 20000)
    except ImportError:  # the two-link kernels before the arm was a description
        from rig.arm.model import plant_vector
        from rig.arm.model import step as old_step
        from rig.control.trace import control_step

        plant = plant_vector((1.0, 1.0), (1.66, 0.42, 0.63, 3.75, 1.25), 9.8)
        state = np.array([0.1, 1.2, 0.3, -0.2])
        xd, vd, kp, kd, h, row = np.ones(2), np.ones(2), np.ones(2), np.ones(2), np.ones(2), np.zeros(16)
        law = per_call(lambda: control_step(1.0, 1.0, 0.1, 1.2, 0.3, -0.2, xd, vd, kp, kd, h, row), 20000)
        step = per_call(lambda: old_step(plant, 0.0, state, 1.0, 2.0, 0.001, 1, True), 20000)
    return {"law_us": law, "step_us": step}


def in_tree(tree: Path) -> dict[str, float]:
    out = subprocess.run(
        [sys.executable, __file__, "--as-base"],
        cwd=tree,
        capture_output=True,
        text=True,
        env={"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin"},
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def compare(base: Path, rounds: int) -> None:
    """The figures at base and here, alternated rounds times in this run: median, spread, ratio."""
    rows = []
    for _ in range(rounds):
        rows.append(("base", in_tree(base)))
        rows.append(("here", in_tree(ROOT)))
    figures = [
        ("paper law", "law_us", "us"),
        ("paper step", "step_us", "us"),
        ("ur5 forward dynamics", "ur5_fd_us", "us"),
        ("ur5 physics_step", "ur5_physics_step_us", "us"),
        ("ur5 control_cycle", "ur5_control_cycle_us", "us"),
        ("ur5 offline 16 iterations", "ur5_offline_run_s", "s"),
        ("paper emulator per SYNC", "paper_emulator_sync_us", "us"),
        ("ur5 emulator per SYNC", "ur5_emulator_sync_us", "us"),
    ]
    print(f"{'':<26} {'base: median (min..max)':>26} {'here: median (min..max)':>26}  here / base")
    for title, key, unit in figures:
        if not all(key in r for _, r in rows):
            continue
        cells = []
        for label in ("base", "here"):
            v = [r[key] for t, r in rows if t == label]
            cells.append((statistics.median(v), min(v), max(v)))
        (b, *_), (h, *_) = cells
        text = [f"{m:.3f} ({lo:.3f}..{hi:.3f}) {unit}" for m, lo, hi in cells]
        print(f"{title:<26} {text[0]:>26} {text[1]:>26}  {h / b:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--base", default=None, help="a commit to compare the paper arm's cycle with")
    ap.add_argument("--base-tree", type=Path, default=None, help="a checked-out tree to compare with instead")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--as-base", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.as_base:
        try:
            ur5 = kernels("ur5")
        except ImportError:  # a commit before the URDF arms
            ur5 = {}
        try:  # the emulator's core for the paper, where the tree has these names
            paper_emulator = {"paper_emulator_sync_us": emulator_sync("paper")}
        except (ImportError, AttributeError, TypeError):
            paper_emulator = {}
        print(json.dumps({**paper_cycle(), **paper_emulator, **{f"ur5_{k}": v for k, v in ur5.items()}}))
        return
    print(
        "arm          n  m   fd (us, compiled)  ABA pinocchio (us, of it binding)  physics_step (us)  "
        "control_cycle (us)  offline 16 iterations (s)  emulator per SYNC (us)"
    )
    for name in SCENARIOS:
        r = kernels(name)
        p = pinocchio(name)
        pin_text = f"{p['aba_us']:.2f} ({p['binding_us']:.2f})" if p else "-"
        print(
            f"{name:<11} {r['n']:>2} {r['m']:>2}   {r['fd_us']:>17.2f}  {pin_text:>33}  {r['physics_step_us']:>17.2f}  "
            f"{r['control_cycle_us']:>18.2f}  {r['offline_run_s']:>25.3f}  {r['emulator_sync_us']:>22.1f}"
        )
    if args.base_tree:
        compare(args.base_tree.resolve(), args.rounds)
    elif args.base:
        with tempfile.TemporaryDirectory() as tmp:
            base = Path(tmp) / "base"
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(base), args.base],
                check=True,
                capture_output=True,
            )
            try:
                compare(base, args.rounds)
            finally:
                subprocess.run(
                    ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)],
                    check=False,
                    capture_output=True,
                )


if __name__ == "__main__":
    main()
