"""U against the closed loop as flown, at random states and next to the target (docs/validation.md,
"Target faces").

Solves a problem file (default: the accurate intercept file), then flies its controller with
``closed_loop`` from 20 states drawn among the free states within ``--cells`` cells of the target
box and from the 20 random states of ``sample_states(controller, 20, seed)`` for seeds 1 and 2.
For each set it prints how many are within max(tol, CI95) (5% near the target, 2% at random), how
many the a posteriori error estimate covers, and the median bias; the solve's seconds and the
closed loops' are printed too. About 5 minutes on 2 cores for the accurate file.

    python benchmarks/accuracy_near_target.py [--problem FILE] [--runs 4000] [--dt 0.05] [--json]
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import numpy as np

import occtoolbox as occt
from occtoolbox.closed_loop import closed_loop, sample_states
from occtoolbox.problems import path
from occtoolbox.sets import cells_outside


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default=str(path("multi_vehicle_intercept_accurate.toml")))
    parser.add_argument("--runs", type=int, default=4000)
    parser.add_argument("--dt", type=float, default=0.05)
    parser.add_argument("--cells", type=float, default=3.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    problem = occt.load_problem(args.problem)
    start = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", occt.AccuracyWarning)
        controller, hjb, bk = occt.solve_segment(problem)
    solve_seconds = time.perf_counter() - start
    free = ~(problem.target_mask | problem.avoid_mask)
    cells = cells_outside(problem.target, problem.grid, problem.coordinates)
    near = np.flatnonzero(free & (cells <= args.cells + 1e-9))
    sets = {"near": (problem.coordinates[:, np.sort(np.random.default_rng(23).choice(near, 20,
                                                                                    replace=False))],
                     0.05)}
    for seed in (1, 2):
        sets[f"random_seed{seed}"] = (sample_states(controller, 20, seed), 0.02)
    report = {"problem": args.problem, "states": problem.grid.size, "solve_seconds": solve_seconds,
              "hjb": hjb.status, "bk": bk.status, "runs": args.runs, "dt": args.dt, "sets": {}}
    for name, (states, tol) in sets.items():
        result = closed_loop(controller, states, runs=args.runs, dt=args.dt, seed=23)
        rows = result.states
        within = sum(abs(s.U - s.mc_mean) <= max(tol * s.mc_mean, 0.5 * (s.ci95[1] - s.ci95[0]))
                     for s in rows)
        report["sets"][name] = {
            "within": int(within), "tolerance": tol, "covered": result.covered,
            "median_bias": float(np.median([s.bias for s in rows])),
            "seconds": result.seconds}
    if args.json:
        print(json.dumps(report))
        return
    print(f"{args.problem}: {problem.grid.size:,} states, solved in {solve_seconds:.1f} s "
          f"(HJB {hjb.status}, Kolmogorov {bk.status})")
    for name, r in report["sets"].items():
        print(f"{name:14s} within max({r['tolerance']:.0%}, CI95): {r['within']:2d} / 20, estimate "
              f"covers: {r['covered']} / 20, median bias {100 * r['median_bias']:+.2f}% "
              f"({r['seconds']:.0f} s)")


if __name__ == "__main__":
    main()
