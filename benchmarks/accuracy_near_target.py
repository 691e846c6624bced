"""U against the closed loop as flown, at random states and next to the target (docs/validation.md,
"Target faces").

Solves a problem file (default: the accurate intercept file), then flies its controller with
``closed_loop`` from 20 states drawn among the free states within ``--cells`` cells of the target
box and from the 20 random states of ``sample_states(controller, 20, seed)`` for seeds 1 and 2.
For each set it prints how many are within max(tol, CI95) (5% near the target, 2% at random), how
many the a posteriori error estimate covers, and the median bias; the solve's seconds and the
closed loops' are printed too. Every set is flown again at dt / 2 (``closed_loop(dt_check=True)``):
how many states' means settled (moved by at most max(0.5%, CI95)), the median and largest change,
and how many are within when judged by the dt / 2 flight. Near the target the paths are short and
a chattering law's mean depends on dt, so dt can be small enough at random states and not there.
About 10 minutes on 2 cores for the accurate file.

    python benchmarks/accuracy_near_target.py [--problem FILE] [--accuracy fast|accurate]
        [--controller FILE.npz] [--runs 4000] [--dt 0.05] [--lookup nearest|linear]
        [--edges free|reflect] [--json]

``--controller`` flies a controller that ``occtoolbox solve`` saved instead of solving the problem
again (the 5-D file takes about 9 minutes to solve).

``--states-from OTHER.toml`` draws the near and random states from the grid of another file of the
same problem (its nodes, in its units) instead of this one's: a graded grid's nodes crowd where it
is graded, so that its own "3 cells" and random nodes would not be the states the other file is
measured at.

``--accuracy`` solves the file with that preset instead of its own scheme and U keys (the "before"
and "after" of docs/validation.md). ``dt_bias`` is the median change of the random seed-1 set's
Monte Carlo mean at dt / 2, and ``dt_bias_noise`` what the two flights' sampling alone gives.
Where the avoid set lies on an edge of the grid (the intercept's r <= 5), the near set is flown
again with walls at the edges (``near_walled``), as U's chains hold a path there, and
``wall_note`` is check's line on it.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from types import SimpleNamespace

import numpy as np

import occtoolbox as occt
from occtoolbox.definition.sets import cells_outside
from occtoolbox.problems import path
from occtoolbox.verification.closed_loop import closed_loop, sample_states


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default=str(path("multi_vehicle_intercept_accurate.toml")))
    parser.add_argument("--runs", type=int, default=4000)
    parser.add_argument("--dt", type=float, default=0.05)
    parser.add_argument("--cells", type=float, default=3.0)
    parser.add_argument("--accuracy", choices=("fast", "accurate"))
    parser.add_argument("--lookup", choices=("nearest", "linear"),
                        help="how the policy is flown (default: the controller's own)")
    parser.add_argument("--edges", choices=("free", "reflect"), default="free")
    parser.add_argument("--controller", help="a saved controller of the problem, flown as it is")
    parser.add_argument("--states-from", help="a problem file whose grid the states are drawn from")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    problem = _problem(args.problem, args.accuracy)
    start = time.perf_counter()
    if args.controller:
        controller = occt.SegmentController.load(args.controller, problem=problem)
        hjb = bk = SimpleNamespace(status=f"loaded from {args.controller}")
    else:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", occt.AccuracyWarning)
            controller, hjb, bk = occt.solve_segment(problem)
    solve_seconds = time.perf_counter() - start
    drawn = occt.load_problem(args.states_from) if args.states_from else problem
    free = ~(drawn.target_mask | drawn.avoid_mask)
    cells = cells_outside(drawn.target, drawn.grid, drawn.coordinates)
    near = np.flatnonzero(free & (cells <= args.cells + 1e-9))
    chosen = np.random.default_rng(23).choice(near, min(20, near.size), replace=False)
    sets = {"near": (drawn.coordinates[:, np.sort(chosen)], 0.05)}  # fewer in 1-D
    for seed in (1, 2):
        sets[f"random_seed{seed}"] = (sample_states(SimpleNamespace(problem=drawn), 20, seed), 0.02)
    if drawn is not problem:
        sets = {name: (_onto(drawn.grid, problem.grid, x), tol) for name, (x, tol) in sets.items()}
    report = {"problem": args.problem, "states_from": args.states_from or args.problem,
              "accuracy": args.accuracy or "as the file says",
              "scheme": problem.scheme.name, "bk_method": problem.settings.bk_method,
              "states": problem.grid.size, "solve_seconds": solve_seconds, "hjb": hjb.status,
              "bk": bk.status, "runs": args.runs, "dt": args.dt,
              "lookup": args.lookup or controller.lookup,
              "edges": args.edges, "sets": {}}
    fly = {"runs": args.runs, "seed": 23, "lookup": args.lookup or controller.lookup,
           "edges": args.edges,
           "dt_check": True}
    flights = {name: (closed_loop(controller, states, dt=args.dt, **fly), tol)
               for name, (states, tol) in sets.items()}
    if args.edges == "free" and flights["near"][0].avoid_walls:
        # the near set again with walls at the grid's edges, where an avoid set on an edge makes
        # U's chains hold a path (docs/validation.md, "Near the target")
        flights["near_walled"] = (closed_loop(controller, sets["near"][0], dt=args.dt,
                                              **{**fly, "edges": "reflect"}), sets["near"][1])
        report["wall_note"] = flights["near"][0].wall_note(0.05)
    for name, (result, tol) in flights.items():
        rows = result.states
        # judged at dt and, with the second flight's mean and CI, at dt / 2
        within = sum(s.within_of(tol) for s in rows)
        within_half = sum(s.within_of(tol, half_dt=True) for s in rows)
        report["sets"][name] = {
            "within": int(within), "within_at_half_dt": int(within_half), "of": len(rows),
            "tolerance": tol, "covered": result.covered,
            "median_bias": float(np.median([s.bias for s in rows])),
            "mean_bias": result.mean_bias[0], "mean_bias_se": result.mean_bias[1],
            "dt_settled": result.dt_settled,
            "median_dt_change": float(np.median(np.abs([s.dt_change for s in rows]))),
            "max_dt_change": float(np.max(np.abs([s.dt_change for s in rows]))),
            "seconds": result.seconds}
    # the time-step bias of the random states, as before: median |MC(dt) / MC(dt/2) - 1|, and what
    # the two flights' sampling alone gives (each flight draws its own noise)
    random1 = flights["random_seed1"][0].states
    report["dt_bias"] = float(np.median([abs(s.dt_change) for s in random1]))
    report["dt_bias_noise"] = float(np.median([
        np.hypot(s.ci95[1] - s.ci95[0], s.half_dt_ci95[1] - s.half_dt_ci95[0]) / 2 / s.half_dt_mean
        for s in random1]))
    if args.json:
        print(json.dumps(report))
        return
    print(f"{args.problem}: {problem.grid.size:,} states, solved in {solve_seconds:.1f} s "
          f"(HJB {hjb.status}, Kolmogorov {bk.status})")
    print(f"time-step bias at dt = {args.dt:g}: median |MC(dt) / MC(dt/2) - 1| = "
          f"{100 * report['dt_bias']:.2f}% (random seed 1; sampling alone: "
          f"{100 * report['dt_bias_noise']:.2f}%)")
    for name, r in report["sets"].items():
        print(f"{name:14s} within max({r['tolerance']:.0%}, CI95): {r['within']:2d} / {r['of']} "
              f"(at dt/2: {r['within_at_half_dt']:2d}), estimate covers: {r['covered']} / "
              f"{r['of']}, median bias {100 * r['median_bias']:+.2f}% (mean "
              f"{100 * r['mean_bias']:+.2f}% +- {100 * r['mean_bias_se']:.2f}%), settled in dt: "
              f"{r['dt_settled']} / {r['of']} (median change {100 * r['median_dt_change']:.2f}%, "
              f"up to {100 * r['max_dt_change']:.2f}%) ({r['seconds']:.0f} s)")


def _onto(source, grid, x: np.ndarray) -> np.ndarray:
    """States ``x`` of the grid ``source`` in the internal coordinates of ``grid`` (the same axes,
    perhaps graded or in other units)."""
    return np.stack([b.from_display(a.to_display(x[d]))
                     for d, (a, b) in enumerate(zip(source.axes, grid.axes, strict=True))])


def _problem(path_: str, accuracy: str | None):
    """The file's problem, or with ``accuracy``'s preset in place of its scheme and U keys."""
    from occtoolbox.definition.problem_file import _extended, problem_from_dict, read_toml

    if accuracy is None:
        return occt.load_problem(path_)
    data = _extended(read_toml(path_), path_)
    data["scheme"] = {k: v for k, v in data.get("scheme", {}).items() if k == "precision"}
    data["scheme"]["accuracy"] = accuracy
    data["solver"] = {k: v for k, v in data.get("solver", {}).items()
                      if k not in ("bk", "bk_margin")}
    return problem_from_dict(data, path_)


if __name__ == "__main__":
    main()
