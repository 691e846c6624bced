"""Stored against on-the-fly transitions: seconds per sweep, sweeps, bytes a state, and the largest
6-D grid that fits a 24 GB machine.

    python benchmarks/on_the_fly.py [--parts paper,six,largest] [--six 6,8] [--largest 26] [--json]

``paper``: the paper grid (100 x 72 x 72, 3 controls), one Gauss-Seidel Bellman sweep of each
storage (best of 3, after a warm-up sweep), the chain's bytes a state and its build time. The stored
sweep is the reference sweep of every benchmark here, timed in the same run.

``six``: the 6-D point mass (benchmarks/problems/point_mass_3d.toml, 27 controls) at ``n`` points
per axis, solved whole on the fly (``mca-vi-otf`` and ``kolmogorov-otf``): sweeps, seconds and
the peak of numpy's allocations (tracemalloc) a state, and the stored chain's size for comparison.

``largest``: the same problem at ``--largest`` points per axis (26^6 = 309 M states: at the
measured ~60 bytes a state the largest that fits in 24 GB), built, and one Bellman and one
Kolmogorov sweep timed; the projected solve time is those sweeps times the sweep counts of the
``six`` grids extrapolated in ``n`` (VI sweeps grow about linearly with the points per axis). A
sweep needs V, the policy and the status, 17 bytes a state, so it runs where the whole solve would
be refused: on a machine with less than 24 GB, set ``OCCTOOLBOX_MEMORY_LIMIT`` to let the grid be
built (the solve's own check refuses it otherwise, as it should).

Each part's numbers go to stderr as soon as they are measured.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
from occtoolbox import build_chain, problem_from_dict
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.problems import path as shipped
from occtoolbox.solving.segment import solve_segment

from _machine import machine, peak_rss_mb
from solve_paper_grid import reference_sweeps

POINT_MASS = Path(__file__).parent / "problems" / "point_mass_3d.toml"


def point_mass(n: int, storage: str = "on-the-fly"):
    data = read_toml(POINT_MASS)
    for axis in data["axis"]:
        axis["n"] = n
    data["scheme"]["storage"] = storage
    if storage == "stored":
        data["solver"] = {**data["solver"], "hjb": "mca-vi", "bk": "kolmogorov"}
    return problem_from_dict(data, f"point mass {n}^6 ({storage})")


def _best(run, repeats: int = 3) -> float:
    run(True)  # compile and touch outside the timing
    best = np.inf
    for i in range(repeats):
        start = time.perf_counter()
        run(i % 2 == 1)
        best = min(best, time.perf_counter() - start)
    return best


def on_the_fly_sweep(chain) -> float:
    V = chain.boundary_values(hjb=True)
    policy = np.zeros(chain.n_states, dtype=np.int64)
    return _best(lambda forward: chain.kernels.bellman_gs_sweep(V, policy, chain.status,
                                                                chain.discount, forward,
                                                                chain.geometry))


def kolmogorov_sweep(chain, repeats: int = 3) -> float:
    U = np.zeros(chain.n_states)
    policy = np.zeros(chain.n_states, dtype=np.int64)
    return _best(lambda forward: chain.kernels.policy_gs_sweep(U, policy, chain.status, forward,
                                                               chain.geometry), repeats)


def paper() -> dict:
    data = read_toml(shipped("multi_vehicle_intercept.toml"))
    stored = problem_from_dict(dict(data), "paper, stored")
    data["scheme"] = {"accuracy": "fast", "storage": "on-the-fly"}
    data["solver"] = {}
    lazy = problem_from_dict(data, "paper, on the fly")
    out = {"grid": list(stored.grid.shape), "states": stored.grid.size}
    for name, problem in (("stored", stored), ("on_the_fly", lazy)):
        start = time.perf_counter()
        chain = build_chain(problem)
        out[f"{name}_build_s"] = round(time.perf_counter() - start, 2)
        out[f"{name}_bytes_a_state"] = round(chain.nbytes / chain.n_states, 1)
        sweep = reference_sweeps(chain, 3) if name == "stored" else on_the_fly_sweep(chain)
        out[f"{name}_sweep_ms"] = round(1e3 * sweep, 1)
        del chain
    out["sweep_ratio"] = round(out["on_the_fly_sweep_ms"] / out["stored_sweep_ms"], 1)
    return out


def six(sizes) -> list[dict]:
    solve_segment(point_mass(5))  # the kernels, compiled outside the measurements
    rows = []
    for n in sizes:
        problem = point_mass(n)
        tracemalloc.start()
        start = time.perf_counter()
        controller, hjb, bk = solve_segment(problem)
        seconds = time.perf_counter() - start
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        K, J = problem.controls.size, 2 * problem.grid.ndim
        rows.append({"n": n, "states": problem.grid.size, "controls": K,
                     "hjb_sweeps": hjb.iterations, "hjb_s": round(hjb.seconds, 1),
                     "hjb_status": hjb.status, "bk_sweeps": bk.iterations,
                     "bk_s": round(bk.seconds, 1), "bk_status": bk.status,
                     "total_s": round(seconds, 1),
                     "U_max": round(float(np.max(controller.time_grid)), 4),
                     "peak_traced_bytes_a_state": round(peak / problem.grid.size, 1),
                     # what the stored chain of the same problem holds (float64 probabilities)
                     "stored_chain_bytes_a_state": K * (J + 1) * 8 + J * 8 + 1})
        del controller
    return rows


def largest(n: int, rows: list[dict]) -> dict:
    problem = point_mass(n)
    start = time.perf_counter()
    chain = build_chain(problem)
    build = time.perf_counter() - start
    sweep = on_the_fly_sweep(chain) if n < 20 else _once(chain)
    bk_sweep = kolmogorov_sweep(chain, 1)
    out = {"n": n, "states": problem.grid.size, "build_s": round(build, 1),
           "hjb_sweep_s": round(sweep, 1), "bk_sweep_s": round(bk_sweep, 1),
           "peak_rss_mb": round(peak_rss_mb())}
    if len(rows) >= 2:
        ns = np.array([r["n"] for r in rows], float)
        for stage in ("hjb", "bk"):
            fit = np.polyfit(ns, [r[f"{stage}_sweeps"] for r in rows], 1)
            out[f"{stage}_sweeps_projected"] = int(round(np.polyval(fit, n)))
        out["projected_solve_h"] = round((out["hjb_sweeps_projected"] * sweep
                                          + out["bk_sweeps_projected"] * bk_sweep) / 3600, 1)
    return out


def _once(chain) -> float:
    """One sweep, timed without a warm-up (a warm-up would double minutes of work)."""
    V = chain.boundary_values(hjb=True)
    policy = np.zeros(chain.n_states, dtype=np.int64)
    chain.kernels.bellman_gs_sweep(V[:0], policy[:0], chain.status[:0], chain.discount, True,
                                   chain.geometry)  # compile on an empty range
    start = time.perf_counter()
    chain.kernels.bellman_gs_sweep(V, policy, chain.status, chain.discount, True, chain.geometry)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--parts", default="paper,six")
    parser.add_argument("--six", default="6,8", help="points per axis of the solved 6-D grids")
    parser.add_argument("--largest", type=int, default=26)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    parts = set(args.parts.split(","))
    result: dict = {"machine": machine()}
    if "paper" in parts:
        result["paper"] = paper()
        print(f"paper: {json.dumps(result['paper'])}", file=sys.stderr, flush=True)
    if "six" in parts or "largest" in parts:
        result["six"] = six([int(n) for n in args.six.split(",")])
        print(f"six: {json.dumps(result['six'])}", file=sys.stderr, flush=True)
    if "largest" in parts:
        result["largest"] = largest(args.largest, result["six"])
    result["peak_rss_mb"] = round(peak_rss_mb())
    if args.json:
        print(json.dumps(result))
        return
    m = result["machine"]
    print(f"machine {m['cores']} cores, {m['cpu']}")
    if "paper" in result:
        p = result["paper"]
        print(f"paper grid {'x'.join(map(str, p['grid']))}: sweep stored {p['stored_sweep_ms']} ms, "
              f"on the fly {p['on_the_fly_sweep_ms']} ms ({p['sweep_ratio']}x); chain "
              f"{p['stored_bytes_a_state']} vs {p['on_the_fly_bytes_a_state']} B/state; build "
              f"{p['stored_build_s']} vs {p['on_the_fly_build_s']} s")
    for r in result.get("six", []):
        print(f"6-D {r['n']}^6 = {r['states']:,} states: VI {r['hjb_sweeps']} sweeps {r['hjb_s']} s, "
              f"U {r['bk_sweeps']} sweeps {r['bk_s']} s, total {r['total_s']} s, peak "
              f"{r['peak_traced_bytes_a_state']} B/state (stored chain alone "
              f"{r['stored_chain_bytes_a_state']})")
    if "largest" in result:
        r = result["largest"]
        print(f"6-D {r['n']}^6 = {r['states']:,} states: build {r['build_s']} s, one Bellman sweep "
              f"{r['hjb_sweep_s']} s, one Kolmogorov sweep {r['bk_sweep_s']} s, peak RSS "
              f"{r['peak_rss_mb']} MB; projected solve {r.get('projected_solve_h', '?')} h")


if __name__ == "__main__":
    main()
