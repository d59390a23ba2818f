"""Offline simulator benchmark: prints figures, asserts nothing.

    .venv/bin/python bench/bench_sim.py [--scenario scenarios/paper.toml] [--batch 256]

1. Wall time of one full run (iterations 0..15, 2001 samples each at 1 kHz) for
   one controller, with RK4 and with the preset's integrator. Aim: <= 0.1 s.
2. Batch mode: S scenarios (payload mass swept) run at once over the cores;
   throughput in scenarios per second.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numba
import numpy as np
from msgspec.structs import replace

from rig.config import load
from rig.offline.simulate import controllers, simulate, simulate_batch

ROOT = Path(__file__).resolve().parent.parent


def timed(fn, repeat):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper.toml")
    ap.add_argument("--controller", default="AILC")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--batch", type=int, default=256)
    args = ap.parse_args()

    base = load(args.scenario)
    print(f"numba {numba.__version__}, {numba.get_num_threads()} threads")
    for integrator in ("rk4", base.sim.integrator):
        s = replace(base, sim=replace(base.sim, integrator=integrator))
        c = controllers(s, [args.controller])[0]
        t0 = time.perf_counter()
        simulate(s, c)  # first call: loads (or compiles) the kernels
        first = time.perf_counter() - t0
        times = timed(lambda s=s, c=c: simulate(s, c), args.repeat)
        n_iter, n = len(s.iteration_numbers), s.samples
        print(
            f"one run, {args.controller}, {integrator}: {n_iter} iterations x {n} samples: "
            f"median {statistics.median(times) * 1e3:.1f} ms, min {min(times) * 1e3:.1f} ms "
            f"({n_iter * n / statistics.median(times) / 1e6:.2f} M control steps/s); first call {first:.2f} s"
        )

    masses = np.linspace(0.0, 4.0, args.batch)
    c = controllers(base, [args.controller])[0]
    cases = [(replace(base, payload=replace(base.payload, mass=float(m))), c) for m in masses]
    simulate_batch(cases[:2])  # load the parallel kernel
    times = timed(lambda: simulate_batch(cases), 3)
    best = min(times)
    print(
        f"batch: {args.batch} scenarios ({args.controller}, payload 0..4 kg) in {best:.2f} s: "
        f"{args.batch / best:.0f} scenarios/s on {numba.get_num_threads()} threads"
    )
    serial = min(timed(lambda: [simulate(s, c) for s, c in cases[:32]], 1)) / 32
    print(f"        (one at a time: {1 / serial:.0f} scenarios/s)")


if __name__ == "__main__":
    main()
