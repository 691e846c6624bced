"""Peers side by side on the same problem: the Kolmogorov system of the paper segment's optimal policy
solved by occtoolbox's GMRES + multigrid, scipy's SuperLU (spsolve) and pyamg-preconditioned GMRES;
the HJB by occtoolbox's policy iteration against MDPSolver's modified policy iteration (C++), and
one Gauss-Seidel VI sweep against pymdptoolbox's; and the minimum time of the deterministic
intercept (v_G = sigma = 0) by occtoolbox's sigma = 0 chain against hj_reachability's level sets,
both against OMPL's exact Dubins T*.

    python benchmarks/peers.py [--n-r 50] [--step 10] [--parts kolmogorov hjb vi min-time]
                               [--starts 10] [--horizon 400] [--json]

MDPSolver maximises reward, discounted or on average. Minimum time to a target is neither: it is a
stochastic shortest path. It runs under the average criterion, with the target absorbing at reward
0, so that no discount changes the problem (a discount < 1 per step would: each step has its own
holding time); its bias is -V up to a constant (see mdp_arrays). It is run at two stopping
tolerances, each in a fresh model, and its error is against occtoolbox's policy iteration to 1e-12.

The default grid is 50 x 36 x 36 (64,800 states). On the paper grid (--n-r 100 --step 5) the
Kolmogorov and VI parts did not finish within 15 minutes (pyamg's tolerance loop and
pymdptoolbox's setup; not split further); --parts min-time runs there.

Each peer is optional (pip install 'occtoolbox[bench]') and skipped with a message when it is not
installed. Kolmogorov errors are max-norm, relative to max U, against a reference solve of the same
chain to a scaled residual of 1e-12. pymdptoolbox needs a discount factor < 1 per step (0.999 here);
it is compared with occtoolbox's Gauss-Seidel sweep on the same chain by the cost of one sweep, not
by convergence. Minimum-time errors are relative to T* at seeded random starts whose shortest path
clears the avoid set.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import time

import numpy as np
import scipy.sparse as sp

from occtoolbox import SolveOptions, build_chain, get_solver, load_problem, problem_from_dict
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.problems import path as shipped
from occtoolbox.solvers import kernels
from occtoolbox.solvers.common import sweep_orders
from occtoolbox.solvers.linear import PolicySystem, _as_csc

from _machine import machine

#: SuperLU's fill-in on a 3-D stencil: on the paper grid (518,400 states) spsolve was killed for
#: memory on the 24 GB machine, so it runs on smaller grids only.
SPSOLVE_MAX_STATES = 120_000


def paper_data(n_r: int, step: float, file: str = "multi_vehicle_intercept.toml") -> dict:
    """A shipped paper file's data on an ``n_r`` x ``360/step`` x ``360/step`` grid, the target box
    widened to at least one angular cell each side."""
    data = read_toml(shipped(file))
    data["axis"][0]["n"] = n_r
    for axis in data["axis"][1:]:
        axis["step"] = step
    data["target"]["phi"] = [-max(10, step), max(10, step)]
    data["target"]["alpha"] = [-max(20, 2 * step), max(20, 2 * step)]
    return data


def paper_problem(n_r: int, step: float):
    if n_r == 100 and step == 5:
        return load_problem(shipped("multi_vehicle_intercept.toml"))
    return problem_from_dict(paper_data(n_r, step), f"paper-{n_r}-{step}")


def kolmogorov_peers(problem, chain, policy) -> dict:
    out = {}
    free = chain.free_mask(hjb=False)
    reference = get_solver("kolmogorov").solve(problem, policy, chain,
                                               options=SolveOptions(tol=1e-12, max_iterations=5000))
    U_ref = reference.value
    scale = float(U_ref.max())

    def error(U):
        return float(np.abs(U - U_ref).max() / scale)

    t0 = time.perf_counter()
    ours = get_solver("kolmogorov").solve(problem, policy, chain,
                                          options=SolveOptions(tol=problem.settings.bk_tol))
    out["occtoolbox GMRES + multigrid"] = {"seconds": round(time.perf_counter() - t0, 3),
                                           "error": error(ours.value), "iterations": ours.iterations}
    target_error = max(error(ours.value), 1e-9)
    system = PolicySystem(chain, policy, free, np.zeros(chain.n_states), chain.dt, 0.0, None)
    A = _as_csc(*system.ops[0])
    b = system.rhs
    if chain.n_states <= SPSOLVE_MAX_STATES:
        from scipy.sparse.linalg import spsolve

        t0 = time.perf_counter()
        U = spsolve(A, b)
        out["scipy spsolve (SuperLU)"] = {"seconds": round(time.perf_counter() - t0, 3),
                                          "error": error(U)}
    else:
        out["scipy spsolve (SuperLU)"] = (f"skipped: {chain.n_states:,} states, above "
                                          f"{SPSOLVE_MAX_STATES:,} (fill-in exhausts memory)")
    if importlib.util.find_spec("pyamg") is None:
        out["pyamg"] = "skipped: pip install pyamg"
    else:
        import pyamg

        t0 = time.perf_counter()
        ml = pyamg.smoothed_aggregation_solver(sp.csr_matrix(A), symmetry="nonsymmetric",
                                               max_coarse=2000)
        setup = time.perf_counter() - t0
        # tighten pyamg's residual tolerance until it matches our max-norm error
        for tol in (1e-6, 1e-8, 1e-10, 1e-12):
            residuals = []
            t1 = time.perf_counter()
            U = ml.solve(b, tol=tol, accel="gmres", maxiter=500, residuals=residuals)
            solve = time.perf_counter() - t1
            if error(U) <= target_error:
                break
        out["pyamg SA + GMRES"] = {"seconds": round(setup + solve, 3), "setup": round(setup, 3),
                                   "error": error(U), "iterations": len(residuals) - 1,
                                   "residual_tol": tol}
    return out


def vi_peers(problem, chain, sweeps: int, discount: float) -> dict:
    """Per-sweep cost of value iteration on the same chain and the same per-step discount."""
    out = {}
    n, K, J = chain.prob.shape
    V = chain.boundary_values(hjb=True)
    forward, backward = sweep_orders(chain)
    policy = np.zeros(n, dtype=np.int64)
    # occtoolbox's sweep with a per-step discount gamma: beta dt = -ln(gamma) for every transition
    beta_dt = -np.log(discount)
    t0 = time.perf_counter()
    for i in range(sweeps):
        kernels.bellman_gs_sweep(V, policy, chain.prob, chain.neighbours, chain.dt, chain.cost_dt,
                                 beta_dt / np.nanmin(chain.dt[np.isfinite(chain.dt)]),
                                 forward if i % 2 == 0 else backward)
    out["occtoolbox Gauss-Seidel VI"] = {"seconds_per_sweep":
                                         round((time.perf_counter() - t0) / sweeps, 4)}
    if importlib.util.find_spec("mdptoolbox") is None:
        out["pymdptoolbox"] = "skipped: pip install pymdptoolbox"
        return out
    import mdptoolbox.mdp

    free = chain.free_mask(hjb=True)
    P, R = [], []
    rows = np.repeat(np.arange(n), J)
    for k in range(K):
        nbr = chain.control_neighbours(k)
        p = np.where(free[:, None], chain.prob[:, k], 0.0)
        moving = np.isfinite(chain.dt[:, k]) & free
        p[~moving] = 0.0
        stay = np.clip(1.0 - p.sum(axis=1), 0.0, None)  # absorbing states, frozen controls stay put
        matrix = sp.csr_matrix((p.ravel(), (rows, nbr.ravel())), shape=(n, n)) + sp.diags(stay)
        P.append(matrix.tocsr())
        R.append(np.where(moving, -np.nan_to_num(chain.cost_dt[:, k], posinf=0.0), -1e3))
    for matrix in P:  # what pymdptoolbox's own check tests, done sparsely
        assert np.allclose(np.asarray(matrix.sum(axis=1)).ravel(), 1.0) and matrix.min() >= -1e-15
    # pymdptoolbox 4.0b3's input check turns each sparse matrix's row sums into an n x n dense
    # array under today's numpy (31 GiB for 64,800 states); it is bypassed after the check above
    mdptoolbox.mdp._util.check = lambda transitions, reward: None
    mdp = mdptoolbox.mdp.ValueIteration(P, np.stack(R, axis=1), discount, max_iter=sweeps,
                                        epsilon=1e-300)
    t0 = time.perf_counter()
    mdp.run()
    out["pymdptoolbox ValueIteration (Jacobi, sparse)"] = {
        "seconds_per_sweep": round((time.perf_counter() - t0) / max(mdp.iter, 1), 4),
        "sweeps": int(mdp.iter), "discount": discount}
    return out


def mdp_arrays(chain) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The HJB chain as a reward-maximising MDP for MDPSolver: per state and action, the jump
    probabilities and their columns (n, K, J), and the reward (n, K).

    Minimum time with an avoid penalty is a stochastic shortest path: the reward of an action is
    minus its cost over the step, less the penalty M times its probability of entering the avoid
    set, whose jumps are sent to one target state instead. Target and avoid states are absorbing at
    reward 0, so the only recurrent class any sensible policy has is the target, of gain 0, and the
    average-reward bias is -V up to a constant: no discount is needed. An action that does not
    move (infinite holding time) stays put at a reward of -1e3 per step, which no optimal policy
    takes.
    """
    n, K, J = chain.prob.shape
    status = chain.status
    interior = status == 0
    sink = int(np.flatnonzero(status == 1)[0])
    probs = np.zeros((n, K, J))
    columns = np.repeat(np.arange(n)[:, None, None], K * J, axis=1).reshape(n, K, J)
    rewards = np.zeros((n, K))
    probs[:, :, 0] = 1.0  # absorbing unless set below
    for k in range(K):
        nbr = chain.control_neighbours(k)
        moving = interior & np.isfinite(chain.dt[:, k])
        p = chain.prob[moving, k]
        into_avoid = status[nbr[moving]] == 2
        cols = np.where(into_avoid, sink, nbr[moving])
        probs[moving, k] = p
        columns[moving, k] = cols
        rewards[moving, k] = -chain.cost_dt[moving, k] - chain.penalty * (p * into_avoid).sum(axis=1)
        rewards[interior & ~moving, k] = -1e3
    return probs, columns, rewards


def mdpsolver_peer(problem, chain, V_ref: np.ndarray, tolerances=(1e-6, 1e-8)) -> dict:
    """MDPSolver's modified policy iteration on the same chain, under the average-reward criterion
    (see :func:`mdp_arrays`), at each stopping tolerance; the error is max |V - V_ref| over the
    interior states, V read as minus the bias relative to the target."""
    if importlib.util.find_spec("mdpsolver") is None:
        return {"MDPSolver": "skipped: pip install mdpsolver"}
    import mdpsolver

    probs, columns, rewards = mdp_arrays(chain)
    lists = rewards.tolist(), probs.tolist(), columns.astype(np.int64).tolist()
    interior = chain.status == 0
    sink = int(np.flatnonzero(chain.status == 1)[0])
    out = {}
    for tol in tolerances:  # a fresh model each time: no warm start from the previous tolerance
        t0 = time.perf_counter()
        model = mdpsolver.model()
        # the discount is not used under the average criterion
        model.mdp(discount=0.99, rewards=lists[0], tranMatProbs=lists[1], tranMatColumns=lists[2])
        setup = time.perf_counter() - t0
        t1 = time.perf_counter()
        model.solve(algorithm="mpi", update="standard", criterion="average", tolerance=tol,
                    parallel=True)
        seconds = time.perf_counter() - t1
        bias = np.asarray(model.getValueVector(), dtype=float)
        V = -(bias - bias[sink])
        out[f"MDPSolver MPI (average reward, tol {tol:g})"] = {
            "seconds": round(seconds, 3), "setup": round(setup, 3),
            "error": float(np.abs(V - V_ref)[interior].max()), "tolerance": tol}
    return out


def hjb_peers(problem, chain) -> dict:
    """The HJB on the same chain: occtoolbox's policy iteration against MDPSolver, both measured
    against a reference solve to 1e-12."""
    reference = get_solver("mca-pi").solve(problem, chain, options=SolveOptions(tol=1e-12))
    t0 = time.perf_counter()
    ours = get_solver("mca-pi").solve(problem, chain, options=SolveOptions(tol=problem.settings.tol))
    interior = chain.status == 0
    out = {"occtoolbox mca-pi": {"seconds": round(time.perf_counter() - t0, 3),
                                 "error": float(np.abs(ours.value - reference.value)[interior].max()),
                                 "iterations": ours.iterations}}
    out.update(mdpsolver_peer(problem, chain, reference.value))
    return out


#: The step lengths of the ladder row (docs/method.md, "Step lengths").
STEP_LADDER = (1.0, 2.0, 4.0, 8.0, 16.0, 32.0)


def deterministic_problem(n_r: int, step: float, scheme: str = "upwind", courants=()):
    """The paper segment with a stationary vehicle (v_G = 0, sigma = 0): its minimum time T* is a
    Dubins shortest path, which OMPL computes exactly (occtoolbox.verification.validation). ``scheme`` is the
    chain: the paper's upwind one, or the semi-Lagrangian one of the accurate file, with the step
    lengths ``courants`` if given."""
    data = paper_data(n_r, step, "multi_vehicle_intercept.toml" if scheme == "upwind" else
                      "multi_vehicle_intercept_accurate.toml")
    data["parameters"].update({"v_G": 0.0, "sigma": 0.0})
    if courants:
        data["scheme"] = {"accuracy": "accurate", "courants": list(courants)}
    return problem_from_dict(data, f"paper-deterministic-{scheme}-{n_r}-{step}")


def _reference_times(problem, count: int) -> tuple[list, np.ndarray]:
    """Seeded random starts whose OMPL shortest path stays clear of the avoid set, and their T*."""
    from occtoolbox.verification.validation import dubins_intercept_states, ompl_intercept_time

    target = [(lo, hi) for _, lo, hi in problem.target.bounds]
    v_a, u_max = float(problem.sde.params["v_A"]), float(problem.controls.upper[0])
    states, times = [], []
    for x0 in dubins_intercept_states(4 * count):
        T, clear = ompl_intercept_time(x0, v_a, u_max, target, problem.avoid[0].value)
        if clear >= problem.avoid[0].value:
            states.append(x0)
            times.append(T)
        if len(states) == count:
            break
    return states, np.array(times)


def min_time_peers(n_r: int, step: float, count: int, horizon: float) -> dict:
    """Minimum time of the deterministic intercept: occtoolbox's sigma = 0 chain (mca-vi) against
    hj_reachability's level-set solve (WENO5, TVD-RK3), both on the same grid, each against OMPL's
    exact T* at the same random starts."""
    out = {}
    if importlib.util.find_spec("ompl") is None:
        return {"skipped": "pip install ompl (the reference T*)"}
    problem = deterministic_problem(n_r, step)
    states, T_ref = _reference_times(problem, count)
    x0 = np.array(states).T

    def errors(T):
        rel = (np.asarray(T) - T_ref) / T_ref
        return {"max_error": float(np.abs(rel).max()), "mean_error": float(rel.mean()),
                "median_abs_error": float(np.median(np.abs(rel))),
                "T": [round(float(t), 2) for t in T]}

    # value iteration: with no noise and a still vehicle some greedy policies never reach the
    # target, which leaves policy iteration's evaluation singular (it says so and names mca-vi)
    for scheme in ("upwind", "semi-lagrangian"):
        chain_problem = deterministic_problem(n_r, step, scheme)
        t0 = time.perf_counter()
        hjb = get_solver("mca-vi").solve(chain_problem, options=SolveOptions(tol=1e-4))
        seconds = time.perf_counter() - t0
        out[f"occtoolbox sigma=0 {scheme} chain (mca-vi, tol 1e-4)"] = {
            "seconds": round(seconds, 3), "iterations": hjb.iterations,
            **errors(chain_problem.grid.interpolate(hjb.value, x0))}
    # the semi-Lagrangian chain with the HJB choosing among step lengths ([scheme] courants): its
    # long steps reach the target from everywhere, and policy iteration converges there, with the
    # same V at these states as value iteration in a quarter of the time (docs/performance.md)
    ladder = deterministic_problem(n_r, step, "semi-lagrangian", courants=STEP_LADDER)
    t0 = time.perf_counter()
    hjb = get_solver("mca-pi").solve(ladder, options=SolveOptions(tol=1e-4))
    seconds = time.perf_counter() - t0
    out[f"occtoolbox sigma=0 semi-lagrangian chain, steps {list(STEP_LADDER)} (mca-pi, tol "
        "1e-4)"] = {"seconds": round(seconds, 3), "iterations": hjb.iterations,
                    "status": hjb.status, **errors(ladder.grid.interpolate(hjb.value, x0))}
    if importlib.util.find_spec("hj_reachability") is None:
        out["hj_reachability"] = "skipped: pip install hj-reachability (JAX, CPU)"
    else:
        row = _hj_reachability(problem, x0, horizon)
        out["hj_reachability (WENO5, TVD-RK3)"] = row | errors(row.pop("T"))
    out["reference T* (OMPL)"] = {"T": [round(float(t), 2) for t in T_ref],
                                  "states": [[round(v, 3) for v in x] for x in states]}
    return {"states": len(states), "T_ref_range": [float(T_ref.min()), float(T_ref.max())],
            "grid": list(problem.grid.shape), "solvers": out}


def _hj_reachability(problem, x0: np.ndarray, horizon: float) -> dict:
    """T(x0) as the first time x0 enters the backward reachable tube of the target box: the tube is
    solved on the problem's grid at 1-unit time slices and its zero crossing interpolated."""
    import hj_reachability as hj
    import jax.numpy as jnp

    v_a = float(problem.sde.params["v_A"])
    u_max = float(problem.controls.upper[0])

    class Intercept(hj.ControlAndDisturbanceAffineDynamics):
        """Relative Dubins dynamics of the intercept with v_G = 0: r' = -v_A cos phi,
        phi' = v_A sin phi / r - u, alpha' = -u."""

        def __init__(self):
            super().__init__("min", "max", hj.sets.Box(jnp.array([-u_max]), jnp.array([u_max])),
                             hj.sets.Box(jnp.zeros(1), jnp.zeros(1)))

        def open_loop_dynamics(self, state, time):
            r, phi, _ = state
            return jnp.array([-v_a * jnp.cos(phi), v_a * jnp.sin(phi) / r, 0.0])

        def control_jacobian(self, state, time):
            return jnp.array([[0.0], [-1.0], [-1.0]])

        def disturbance_jacobian(self, state, time):
            return jnp.zeros((3, 1))

    axes = problem.grid.axes
    lo = np.array([a.lo for a in axes])
    hi = np.array([a.hi if not a.periodic else a.lo + a.n * a.step for a in axes])
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.array(lo), jnp.array(hi)), tuple(a.n for a in axes), periodic_dims=(1, 2))
    # a signed box function of the target: negative inside, zero on its faces
    states = np.asarray(grid.states)
    box = [(problem.grid.index(name), a, b) for name, a, b in problem.target.bounds]
    parts = []
    for d, a, b in box:
        centre, half = (a + b) / 2, (b - a) / 2
        offset = states[..., d] - centre
        if axes[d].periodic:
            offset = (offset + np.pi) % (2 * np.pi) - np.pi
        parts.append((np.abs(offset) - half) / half)
    initial = jnp.array(np.max(parts, axis=0))
    settings = hj.SolverSettings.with_accuracy(
        "very_high", hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
    times = np.linspace(0.0, -horizon, int(horizon) + 1)
    t0 = time.perf_counter()
    values = np.asarray(hj.solve(settings, Intercept(), grid, jnp.array(times), initial,
                                 progress_bar=False))
    seconds = time.perf_counter() - t0
    # the two grids have the same nodes in the same (C) order, so occtoolbox's interpolation reads
    # each time slice: at[k, i] is the tube's value at start i after |times[k]|
    at = np.stack([problem.grid.interpolate(v.ravel(), x0) for v in values])
    inside = at <= 0.0
    k = np.argmax(inside, axis=0)
    T = []
    for i in range(x0.shape[1]):
        if not inside[:, i].any():
            T.append(np.inf)
        elif k[i] == 0:
            T.append(0.0)
        else:  # the zero crossing between slices k - 1 and k, linearly
            a, b = at[k[i] - 1, i], at[k[i], i]
            T.append(float(-times[k[i] - 1] + (times[k[i] - 1] - times[k[i]]) * a / (a - b)))
    return {"seconds": round(seconds, 3), "T": T, "time_slices": len(times),
            "note": "first call, JAX compilation included"}


PARTS = ("kolmogorov", "hjb", "vi", "min-time")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-r", type=int, default=50)
    parser.add_argument("--step", type=float, default=10)
    parser.add_argument("--sweeps", type=int, default=20)
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS,
                        help="which comparisons to run (default: all)")
    parser.add_argument("--starts", type=int, default=10, help="random starts for the T* check")
    parser.add_argument("--horizon", type=float, default=400.0, help="hj_reachability's horizon")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.starts < 1 or args.horizon <= 0:
        parser.error("--starts must be at least 1 and --horizon positive")
    problem = paper_problem(args.n_r, args.step)
    report = {"machine": machine(), "states": problem.grid.size}
    if {"kolmogorov", "hjb", "vi"} & set(args.parts):
        chain = build_chain(problem)
        hjb = get_solver("mca-pi").solve(problem, chain,
                                         options=SolveOptions(tol=problem.settings.tol))
    if "kolmogorov" in args.parts:
        report["kolmogorov"] = kolmogorov_peers(problem, chain, hjb.policy)
    if "hjb" in args.parts:
        report["hjb"] = hjb_peers(problem, chain)
    if "vi" in args.parts:
        report["value_iteration"] = vi_peers(problem, chain, args.sweeps, 0.999)
    if "min-time" in args.parts:
        report["min_time"] = min_time_peers(args.n_r, args.step, args.starts, args.horizon)
    if args.json:
        print(json.dumps(report))
        return
    print(f"machine  {report['machine']}; {report['states']:,} states")
    if "kolmogorov" in report:
        show(report["kolmogorov"], "occtoolbox GMRES + multigrid", "seconds", "s")
    if "hjb" in report:
        show(report["hjb"], "occtoolbox mca-pi", "seconds", "s")
    if "value_iteration" in report:
        show(report["value_iteration"], "occtoolbox Gauss-Seidel VI", "seconds_per_sweep",
             "s per sweep")
    if "min_time" not in report:
        return
    m = report["min_time"]
    if "skipped" in m:
        print(f"  minimum time: skipped, {m['skipped']}")
        return
    print(f"  minimum time, v_G = sigma = 0, {m['states']} random starts (T* {m['T_ref_range'][0]:.0f}"
          f"-{m['T_ref_range'][1]:.0f}, OMPL):")
    for name, row in m["solvers"].items():
        if isinstance(row, str):
            print(f"  {name:44s} {row}")
        elif "seconds" not in row:
            print(f"  {name:44s} T* = {row['T']}")
        else:
            print(f"  {name:44s} {row['seconds']:9.3f} s  |error| median "
                  f"{row['median_abs_error']:.1%}, max {row['max_error']:.1%}; mean "
                  f"{row['mean_error']:+.1%}; T = {row['T']}")


def show(rows: dict, ours: str, key: str, unit: str) -> None:
    """One line per peer: its time, as a multiple of ours, and its error where it has one."""
    base = rows[ours][key]
    for name, row in rows.items():
        if isinstance(row, str):  # skipped, with the reason
            print(f"  {name:44s} {row}")
            continue
        error = f"  error {row['error']:.1e}" if "error" in row else ""
        print(f"  {name:44s} {row[key]:9.4f} {unit}  ({row[key] / base:6.1f}x ours){error}")


if __name__ == "__main__":
    main()
