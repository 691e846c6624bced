"""Scaling of the paper segment's solve with the grid: 50x36x36, 100x72x72, 200x144x144.

    python benchmarks/scaling.py [--grids 50,100,200] [--json]

For each grid: states, HJB and Kolmogorov seconds and iterations (policy updates, GMRES iterations),
and the growth factor against the previous grid (8x the states each). The reference Gauss-Seidel
kernel is timed for a fixed number of sweeps on each grid in the same run, so ratios are measured
side by side.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from occtoolbox import SolveOptions, build_chain, get_solver, problem_from_dict
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.problems import path as shipped

from _machine import machine, peak_rss_mb
from solve_paper_grid import reference_sweeps


def grid_problem(n_r: int):
    data = read_toml(shipped("multi_vehicle_intercept.toml"))
    step = {50: 10, 100: 5, 200: 2.5}[n_r]
    data["axis"][0]["n"] = n_r
    data["axis"][1]["step"] = step
    data["axis"][2]["step"] = step
    return problem_from_dict(data, f"paper grid {n_r}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grids", default="50,100,200")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = []
    for n_r in (int(g) for g in args.grids.split(",")):
        problem = grid_problem(n_r)
        t0 = time.perf_counter()
        chain = build_chain(problem)
        t_chain = time.perf_counter() - t0
        hjb = get_solver("mca-pi").solve(problem, chain,
                                         options=SolveOptions(tol=1e-4, on_failure="ignore"))
        bk = get_solver("kolmogorov").solve(problem, hjb.policy, chain,
                                            options=SolveOptions(tol=1e-6, on_failure="ignore"))
        sweep = reference_sweeps(chain, 10)
        total = t_chain + hjb.seconds + bk.seconds
        row = {"grid": list(problem.grid.shape), "states": problem.grid.size,
               "chain_s": round(t_chain, 2), "hjb_s": round(hjb.seconds, 2), "hjb_status": hjb.status,
               "hjb_iterations": hjb.iterations, "bk_s": round(bk.seconds, 2), "bk_status": bk.status,
               "bk_iterations": bk.iterations, "total_s": round(total, 2),
               "reference_sweep_ms": round(1e3 * sweep, 2),
               "total_in_reference_sweeps": round(total / sweep, 1),
               "growth": round(total / rows[-1]["total_s"], 2) if rows else None,
               "peak_rss_mb": round(peak_rss_mb(), 0)}
        rows.append(row)
        del problem, chain
    result = {"machine": machine(), "rows": rows}
    if args.json:
        print(json.dumps(result))
        return
    m = result["machine"]
    print(f"machine {m['cores']} cores, {m['cpu']}")
    print(f"{'grid':>14s} {'states':>10s} {'chain':>7s} {'HJB':>8s} {'(PI)':>5s} {'BK':>8s} {'(it)':>5s} "
          f"{'total':>8s} {'growth':>7s} {'GS sweep':>9s} {'peak RSS':>9s}")
    for r in rows:
        g = "x".join(map(str, r["grid"]))
        print(f"{g:>14s} {r['states']:>10,d} {r['chain_s']:>6.2f}s {r['hjb_s']:>7.2f}s "
              f"{r['hjb_iterations']:>5d} {r['bk_s']:>7.2f}s {r['bk_iterations']:>5d} {r['total_s']:>7.2f}s "
              f"{r['growth'] or '-':>7} {r['reference_sweep_ms']:>7.1f}ms "
              f"{r['peak_rss_mb']:>7.0f}MB")


if __name__ == "__main__":
    main()
