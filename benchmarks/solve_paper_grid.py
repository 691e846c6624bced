"""Solve the paper's segment (100 x 72 x 72 = 518,400 states, 3 controls) and time each stage.

    python benchmarks/solve_paper_grid.py [--problem FILE] [--method mca-pi] [--json]
                                          [--reference-sweeps 50] [--no-cli]

Prints states, method, iterations, seconds per stage (chain, HJB, Kolmogorov) and peak RSS. It also
times the reference Gauss-Seidel value-iteration kernel, always on the paper's upwind chain, for a
fixed number of sweeps in the same run (and, on an upwind chain, one fine line Gauss-Seidel sweep
of the optimal policy's system with the smoother's compact rows and without), so speed-ups are
ratios measured side by side rather than absolute times. Unless ``--no-cli``, it then times
``occtoolbox solve FILE`` in a fresh process, as a user runs it (wall time from start to file
written, and that process's peak RSS).

``--problem problems/multi_vehicle_intercept_accurate.toml`` times the semi-Lagrangian file;
``--problem problems/intercept_correlated_5d.toml --method mca-pi-otf`` the 5-D on-the-fly one
(about 8 minutes in process and 8 more as a fresh process on 2 cores).
"""

from __future__ import annotations

import argparse
import compileall
import importlib.util
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import occtoolbox
from occtoolbox import SolveOptions, build_chain, get_solver, load_problem
from occtoolbox.chains.chain import MarkovChain
from occtoolbox.problems import path as shipped
from occtoolbox.solvers import kernels
from occtoolbox.solvers.common import sweep_orders
from occtoolbox.solvers.linear import LineSmoother, PolicySystem, hierarchy_for

from _machine import machine, peak_rss_mb

PAPER = "multi_vehicle_intercept.toml"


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


def line_sweeps(chain, policy, sweeps: int) -> dict | None:
    """Milliseconds per line Gauss-Seidel sweep of the fine level of ``policy``'s HJB system, with
    the smoother's compact off-line rows (the default) and reading the whole stencil (``lean``, the
    on-the-fly solvers' choice), alternated three times; None where the chain has no line smoother."""
    free = chain.free_mask(hjb=True)
    hierarchy = hierarchy_for(chain, free)
    if hierarchy is None:
        return None
    system = PolicySystem(chain, policy, free, chain.boundary_values(hjb=True), chain.cost_dt,
                          chain.discount, hierarchy)
    weights, nbr, diag = system.ops[0]
    compact = system.lines[0]
    if compact is None:
        return None
    lean = LineSmoother(weights, nbr, diag, hierarchy.shapes[0], hierarchy.line_axis,
                        system.blocks[0], compact=False)
    b = np.random.default_rng(0).normal(size=chain.n_states)
    best = {"compact": np.inf, "lean": np.inf}
    for _ in range(3):
        for name, smoother in (("compact", compact), ("lean", lean)):
            x = np.zeros_like(b)
            smoother.sweep(weights, nbr, b, x, True)  # compiled and paged in outside the timing
            start = time.perf_counter()
            for _ in range(sweeps):
                smoother.sweep(weights, nbr, b, x, True)
            best[name] = min(best[name], (time.perf_counter() - start) / sweeps)
    return {name: round(1e3 * seconds, 3) for name, seconds in best.items()}


def bytecode_as_installed() -> bool:
    """Write the bytecode of every occtoolbox module, as ``pip install`` does when it installs them.

    An editable install has none where ``PYTHONDONTWRITEBYTECODE`` is set (this project's machines
    set it): every fresh process then compiles about 55 modules from source, about 0.1 s (the
    solve's imports took 0.82 s against 0.72 s, medians of 5) that a user of a regular install
    never waits for. Returns whether every module compiled."""
    folders = {Path(occtoolbox.__file__).parent,
               *map(Path, importlib.util.find_spec("occtoolbox.solvers").submodule_search_locations)}
    return all(compileall.compile_dir(folder, quiet=1) for folder in sorted(folders))


def fresh_process(problem_file: str, method: str) -> dict:
    """Wall seconds and peak RSS of ``occtoolbox solve`` in a new process (numba cache warm, the
    modules' bytecode written as a regular install has it)."""
    compiled = bytecode_as_installed()
    with tempfile.TemporaryDirectory() as folder:
        out = Path(folder) / "controller.npz"
        cmd = [sys.executable, "-m", "occtoolbox", "solve", problem_file, "--out", str(out),
               "--method", method, "--json", "--quiet"]
        start = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        wall = time.perf_counter() - start
        if proc.returncode != 0:
            raise SystemExit(f"occtoolbox solve failed: {proc.stderr.strip()}")
        child = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        stages = json.loads(proc.stdout)["seconds"]
        # what the command does not time itself: the interpreter, imports, numba cache loading
        stages["startup"] = round(wall - stages["total"], 3)
        return {"wall_seconds": round(wall, 2), "peak_rss_mb": round(child, 1), "stages": stages,
                "bytecode_written": compiled}


def run(problem_file: str, method: str, reference: int, cli: bool) -> dict:
    problem = load_problem(problem_file)
    t0 = time.perf_counter()
    chain = build_chain(problem)
    t_chain = time.perf_counter() - t0
    hjb = get_solver(method).solve(problem, chain, options=SolveOptions(tol=problem.settings.tol))
    bk = get_solver(problem.settings.bk_method).solve(problem, hjb.policy, chain,
                                                     options=SolveOptions(tol=problem.settings.bk_tol))
    peak = peak_rss_mb()
    stored_upwind = isinstance(chain, MarkovChain) and chain.structured
    yardstick = chain if stored_upwind else build_chain(load_problem(shipped(PAPER)))
    per_sweep = reference_sweeps(yardstick, reference) if reference else None
    lines = line_sweeps(chain, hjb.policy, reference) if reference and stored_upwind else None
    return {
        "machine": machine(),
        "problem": problem.name,
        "scheme": problem.scheme.name,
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
        "line_sweep_ms": lines,
        "peak_rss_mb": round(peak, 1),
        "cli": fresh_process(problem_file, method) if cli else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default=str(shipped(PAPER)))
    parser.add_argument("--method", default="mca-pi")
    parser.add_argument("--reference-sweeps", type=int, default=50)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--no-cli", action="store_true", help="skip the fresh-process timing")
    args = parser.parse_args()
    # Warm the numba caches on a tiny problem so compile time is not billed to a stage (an
    # on-the-fly backend's kernels compile per set of dynamics: the first run of a file pays them)
    tiny = load_problem(shipped("double_integrator_2d.toml"))
    if get_solver(args.method).storages == ("stored",):
        get_solver(args.method).solve(tiny, options=SolveOptions(tol=1e-3, on_failure="ignore"))
    r = run(args.problem, args.method, args.reference_sweeps, not args.no_cli)
    if args.json:
        print(json.dumps(r))
        return
    m = r["machine"]
    print(f"machine      {m['cores']} cores, {m['cpu']}, Python {m['python']}")
    print(f"problem      {r['problem']}: {r['states']:,} states x {r['controls']} controls, "
          f"{r['scheme']} scheme")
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
    if r["line_sweep_ms"]:
        ls = r["line_sweep_ms"]
        print(f"line sweep   fine level, compact rows {ls['compact']:.2f} ms, whole stencil (lean) "
              f"{ls['lean']:.2f} ms")
    print(f"peak RSS     {r['peak_rss_mb']:.0f} MiB (after HJB and Kolmogorov)")
    if r["cli"]:
        c = r["cli"]
        st = c["stages"]
        print(f"fresh CLI    occtoolbox solve: {c['wall_seconds']:.1f} s wall, peak RSS "
              f"{c['peak_rss_mb']:.0f} MiB: startup and imports {st['startup']:.2f}, load "
              f"{st['load']:.2f}, chain {st['chain']:.2f}, HJB {st['hjb']:.2f}, Kolmogorov "
              f"{st['bk']:.2f}, other {st['solve_other']:.2f}, save {st['save']:.2f} s")


if __name__ == "__main__":
    main()
