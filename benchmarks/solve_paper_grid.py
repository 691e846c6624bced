"""Solve the paper's segment (100 x 72 x 72 = 518,400 states, 3 controls) and time each stage.

    python benchmarks/solve_paper_grid.py [--method mca-pi] [--json] [--reference-sweeps 50]

Prints states, method, iterations, seconds per stage (chain, HJB, Kolmogorov) and peak RSS. It also
times the reference Gauss-Seidel value-iteration kernel for a fixed number of sweeps in the same run,
so speed-ups are ratios measured side by side rather than absolute times.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from occtoolbox import get_solver, load_problem
from occtoolbox.problems import path as shipped
from occtoolbox.solvers import kernels
from occtoolbox.solvers.common import SolveOptions
from occtoolbox.solvers.mca_vi import sweep_orders

from _machine import machine, peak_rss_mb


def reference_sweeps(chain, sweeps: int) -> float:
    """Seconds per Gauss-Seidel Bellman sweep of the reference solver's kernel."""
    V = chain.boundary_values(hjb=True)
    policy = np.zeros(chain.n_states, dtype=np.int64)
    forward, _ = sweep_orders(chain)
    kernels.bellman_gs_sweep(V, policy, chain.prob, chain.neighbours, chain.dt, chain.cost_dt,
                             chain.discount, forward[:10])  # compile outside the timing
    start = time.perf_counter()
    for _ in range(sweeps):
        kernels.bellman_gs_sweep(V, policy, chain.prob, chain.neighbours, chain.dt, chain.cost_dt,
                                 chain.discount, forward)
    return (time.perf_counter() - start) / sweeps


def run(problem_file: str, method: str, reference: int) -> dict:
    problem = load_problem(problem_file)
    t0 = time.perf_counter()
    chain = problem.chain
    t_chain = time.perf_counter() - t0
    hjb = get_solver(method).solve(problem, options=SolveOptions(tol=problem.settings.tol))
    bk = get_solver("kolmogorov").solve(problem, policy=hjb.policy,
                                        options=SolveOptions(tol=problem.settings.bk_tol))
    per_sweep = reference_sweeps(chain, reference) if reference else None
    return {
        "machine": machine(),
        "problem": problem.name,
        "states": problem.grid.size,
        "controls": problem.controls.size,
        "method": method,
        "chain": {"seconds": round(t_chain, 3), "megabytes": round(chain.nbytes / 2**20, 1)},
        "hjb": {**hjb.summary(), "status": hjb.status, "error_bound": hjb.error_bound,
                "krylov_iterations": hjb.info.get("krylov_iterations")},
        "bk": {**bk.summary(), "status": bk.status},
        "U_max": float(bk.value.max()),
        "reference_gs_sweep_seconds": None if per_sweep is None else round(per_sweep, 5),
        "hjb_in_reference_sweeps": None if per_sweep is None else round(hjb.seconds / per_sweep, 1),
        "bk_in_reference_sweeps": None if per_sweep is None else round(bk.seconds / per_sweep, 1),
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default=str(shipped("multi_vehicle_intercept.toml")))
    parser.add_argument("--method", default="mca-pi")
    parser.add_argument("--reference-sweeps", type=int, default=50)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    # Warm the numba caches on a tiny problem so compile time is not billed to a stage.
    get_solver(args.method).solve(load_problem(shipped("double_integrator_2d.toml")),
                                  options=SolveOptions(tol=1e-3, on_failure="ignore"))
    r = run(args.problem, args.method, args.reference_sweeps)
    if args.json:
        print(json.dumps(r))
        return
    m = r["machine"]
    print(f"machine      {m['cores']} cores, {m['cpu']}, Python {m['python']}")
    print(f"problem      {r['problem']}: {r['states']:,} states x {r['controls']} controls")
    print(f"chain        {r['chain']['seconds']:.2f} s, {r['chain']['megabytes']} MiB")
    h, b = r["hjb"], r["bk"]
    print(f"HJB          {h['method']}: {h['seconds']:.2f} s, {h['iterations']} iterations "
          f"({h['krylov_iterations']} Krylov), residual {h['residual']:.2e}, "
          f"error bound {h['error_bound']:.2e} [{h['status']}]")
    print(f"Kolmogorov   {b['seconds']:.2f} s, {b['iterations']} iterations, residual "
          f"{b['residual']:.2e} [{b['status']}]")
    if r["reference_gs_sweep_seconds"]:
        print(f"reference    one Gauss-Seidel sweep {1e3 * r['reference_gs_sweep_seconds']:.1f} ms: "
              f"HJB = {r['hjb_in_reference_sweeps']} sweeps, Kolmogorov = "
              f"{r['bk_in_reference_sweeps']} sweeps")
    print(f"peak RSS     {r['peak_rss_mb']:.0f} MiB")


if __name__ == "__main__":
    main()
