"""Deterministic problems against their closed-form minimum time, grid by grid (issue 23, item 3).

    python benchmarks/deterministic.py [--sizes 101 201 401 801] [--states 200]
                                       [--graded-width 0.1] [--graded-courant 3]
                                       [--courants 1 2 4 8 16 32] [--json]

The double integrator ``x'' = u``, ``|u| <= 1``, to the box ``[-0.05, 0.05]^2`` (the shipped
``double_integrator_2d.toml`` with ``sigma = 0`` and the default, accurate, configuration) on
``n x n`` grids, and the shipped ``boat_current_2d.toml``. For each it prints the solve's seconds
and the fraction of seeded random states where V, U (linear lookup) and the controller as flown
(``closed_loop``, two runs, dt 5e-4 for the double integrator and 2e-3 for the boat, on the first 60
states) are within 2% of the exact time T* (``tests/reference_problems.py``), with the median
relative error. Each double-integrator size is solved a second time on a grid graded toward the
box (``occtoolbox.definition.grading.graded``, both axes, ``--graded-width``) at ``courant =
--graded-courant``; its states are mapped onto that grid. With ``--courants`` every problem is
solved a second time with those step lengths (``[scheme] courants``, docs/method.md, "Step
lengths"). Peak memory is that of this process.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
sys.path.insert(0, str(Path(__file__).parents[1] / "tests"))
from occtoolbox import closed_loop, problem_from_dict, solve_segment
from occtoolbox.definition.grading import graded
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.problems import path

from _machine import machine, peak_rss_mb
from reference_problems import boat_current_time, double_integrator_time, states_outside_box

FLOWN = 60


def _row(label: str, problem, x: np.ndarray, exact: np.ndarray, dt: float, grading=None) -> dict:
    """One solve against the exact times; ``grading`` maps the states onto a graded grid."""
    x = x if grading is None else grading.to_grid(x)
    start = time.perf_counter()
    controller, hjb, bk = solve_segment(problem)
    seconds = time.perf_counter() - start
    flown = np.array([s.mc_mean for s in closed_loop(controller, x[:, :FLOWN], runs=2, dt=dt,
                                                     seed=1).states])
    row = {"problem": label, "states": problem.grid.size, "solve_seconds": round(seconds, 2),
           "hjb": hjb.status, "bk": bk.status, "bk_method": problem.settings.bk_method}
    for name, values, reference in (("V", controller.value(x, "linear"), exact),
                                    ("U", controller.expected_time(x, "linear"), exact),
                                    ("flown", flown, exact[:FLOWN])):
        error = values / reference - 1.0
        row[name] = {"within_2pct": float(np.mean(np.abs(error) <= 0.02)),
                     "median_error": float(np.median(error))}
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[101, 201, 401, 801])
    parser.add_argument("--states", type=int, default=200)
    parser.add_argument("--graded-width", type=float, default=0.1)
    parser.add_argument("--graded-courant", type=float, default=3.0)
    parser.add_argument("--courants", type=float, nargs="+",
                        help="also solve each problem with these step lengths")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = []
    x = states_outside_box(0.8, 0.05, args.states, seed=1)
    exact = double_integrator_time(x)
    for n in args.sizes:
        data = read_toml(path("double_integrator_2d.toml"))
        data["parameters"]["sigma"] = 0.0
        data["axis"][0]["n"] = data["axis"][1]["n"] = n
        del data["scheme"]
        rows.append(_row(f"double integrator, {n} x {n}", problem_from_dict(data), x, exact, 5e-4))
        if args.courants:
            rows.append(_row(f"  steps {args.courants}", problem_from_dict(
                {**data, "scheme": {"accuracy": "accurate", "courants": args.courants}}), x, exact, 5e-4))
        data["scheme"] = {"accuracy": "accurate", "courant": args.graded_courant}
        width = args.graded_width
        data, grading = graded(data, {"x": (0.0, width), "v": (0.0, width)})
        rows.append(_row(f"  graded {width:g}, courant {args.graded_courant:g}",
                         problem_from_dict(data), x, exact, 5e-4, grading))
    boat = problem_from_dict(read_toml(path("boat_current_2d.toml")))
    xb = states_outside_box(3.5, 0.5, args.states, seed=1)
    rows.append(_row("boat in a current, shipped", boat, xb, boat_current_time(xb), 2e-3))
    if args.courants:
        data = read_toml(path("boat_current_2d.toml"))
        data["scheme"] = {"accuracy": "accurate", "courants": args.courants}
        rows.append(_row(f"  steps {args.courants}", problem_from_dict(data), xb,
                         boat_current_time(xb), 2e-3))
    report = {"machine": machine(), "rows": rows, "peak_rss_mb": peak_rss_mb()}
    if args.json:
        print(json.dumps(report))
        return
    for r in rows:
        parts = ", ".join(f"{k} {100 * r[k]['within_2pct']:.0f}% within 2% "
                          f"(median {100 * r[k]['median_error']:+.2f}%)" for k in ("V", "U", "flown"))
        print(f"{r['problem']:32s} {r['states']:>9,} states  {r['solve_seconds']:6.1f} s  {parts}")
    print(f"peak RSS {report['peak_rss_mb']:.0f} MB")


if __name__ == "__main__":
    main()
