"""``casadi-mintime``: deterministic (sigma = 0) minimum-time optimal control with CasADi + IPOPT.

The problem file's drift expressions compile to CasADi symbols through the same safe parser used for
the Markov chain, so one definition drives every solver. Formulation: free final time by time scaling
``t = T tau``, multiple shooting with RK4 on ``intervals`` pieces of piecewise-constant control,
control bounds from the control set's range, the target box at the final node (periodic axes through
``cos(x - centre) >= cos(half width)``), one-sided avoid sets as path constraints at every node.
Several initial guesses (constant minimum, middle and maximum control: turn one way, go straight,
turn the other way) are solved; the best feasible one is kept. casadi is imported only here.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass

import numpy as np

from occtoolbox.checks import finite_points, integer, real
from occtoolbox.errors import ArgumentError, DimensionError
from occtoolbox.registry import Solver, register
from occtoolbox.result import CONVERGED, FAILED, SolveResult
from occtoolbox.sets import HalfSpace

SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass(frozen=True)
class MinTimeOptions:
    """Discretisation and IPOPT settings of the minimum-time solver.

    Parameters
    ----------
    intervals : int
        Shooting intervals (piecewise-constant control pieces).
    rk_steps : int
        RK4 steps per interval.
    horizon : float
        Length of the forward simulations that build the initial guesses.
    t_guess : float, optional
        Override the final-time guess of every initial guess.
    tol : float
        IPOPT tolerance.
    max_iter : int
        IPOPT iteration limit per guess.
    """

    intervals: int = 80
    rk_steps: int = 4
    horizon: float = 1000.0
    t_guess: float | None = None
    tol: float = 1e-9
    max_iter: int = 3000

    def __post_init__(self) -> None:
        integer("intervals", self.intervals, minimum=2, maximum=100_000)
        integer("rk_steps", self.rk_steps, minimum=1, maximum=1000)
        real("horizon", self.horizon, positive=True)
        if self.t_guess is not None:
            real("t_guess", self.t_guess, positive=True)
        real("tol", self.tol, positive=True)
        integer("max_iter", self.max_iter, minimum=1)


def _target_distance(problem, x: np.ndarray) -> np.ndarray:
    """How far states ``x`` (ndim, n) are from the target box, in units of each interval."""
    total = np.zeros(x.shape[1])
    for name, lo, hi in problem.target.bounds:
        d = problem.grid.index(name)
        axis = problem.grid.axes[d]
        width = max(hi - lo, axis.step)
        if axis.periodic:
            centre = 0.5 * (lo + hi)
            off = np.abs(np.mod(x[d] - centre + math.pi, 2 * math.pi) - math.pi) - 0.5 * (hi - lo)
        else:
            off = np.maximum(lo - x[d], x[d] - hi)
        total += np.maximum(off, 0.0) / width
    return total


def _guess(problem, x0: np.ndarray, control, options: MinTimeOptions):
    """Simulate the feedback ``control(x) -> u``; the guess ends where the path is nearest the target.

    Returns the final-time guess and the states and controls at the shooting nodes.
    """
    steps = 4000
    h = options.horizon / steps
    xs = np.empty((x0.size, steps + 1))
    us = np.empty((problem.controls.values.shape[1], steps))
    xs[:, 0] = x0
    for k in range(steps):
        us[:, k] = np.clip(control(xs[:, k]), problem.controls.lower, problem.controls.upper)
        b, _ = problem.sde.evaluate(xs[:, k:k + 1], us[:, k])
        xs[:, k + 1] = xs[:, k] + h * b[:, 0]
    with np.errstate(invalid="ignore"):
        dist = _target_distance(problem, xs)
    dist[~np.all(np.isfinite(xs), axis=0)] = np.inf
    k = max(int(np.argmin(dist[1:])) + 1, 1)
    T = options.t_guess or k * h
    idx = np.linspace(0, k, options.intervals + 1).round().astype(int)
    return T, xs[:, idx], us[:, np.minimum(idx[:-1], steps - 1)]


@register
class CasadiMinTime(Solver):
    """Deterministic minimum time from one initial state (validation of the stochastic solvers)."""

    name = "casadi-mintime"
    kind = "mintime"
    requires = ("casadi",)
    install_hint = "install it with pip install 'occtoolbox[casadi]'"

    def can_solve(self, problem) -> tuple[bool, str]:
        if problem.sde.drift_expressions is None:
            return False, ("casadi-mintime needs dynamics written as expressions (a problem file), "
                           "not Python callables")
        if problem.target is None:
            return False, "casadi-mintime needs a target box"
        if any(not isinstance(r, HalfSpace) for r in problem.avoid):
            return False, "casadi-mintime supports one-sided avoid sets (such as r <= 5) only"
        return True, ""

    def solve(self, problem, x0=None, options: MinTimeOptions | None = None,
              guess_policies=()) -> SolveResult:
        """Minimum time from ``x0`` (internal units).

        ``guess_policies`` adds initial guesses from feedback laws ``u = policy(x)``, for example an
        MCA controller's ``control``; the constant-control guesses are always tried as well.
        """
        import casadi as ca

        ok, why = self.can_solve(problem)
        if not ok:
            raise ArgumentError(why)
        if x0 is None:
            raise ArgumentError("casadi-mintime needs the initial state x0")
        grid = problem.grid
        x0 = np.asarray(x0, dtype=float).ravel()
        if x0.size != grid.ndim:
            raise DimensionError(f"x0 must have {grid.ndim} components {grid.names}, got {x0.size}")
        x0 = finite_points(x0, grid.names)[:, 0]
        options = options or MinTimeOptions()
        start = time.perf_counter()
        n, m, N = grid.ndim, len(problem.controls.names), options.intervals
        xs = ca.SX.sym("x", n)
        us = ca.SX.sym("u", m)
        env = dict(problem.sde.params)
        env.update({name: xs[i] for i, name in enumerate(grid.names)})
        env.update({name: us[i] for i, name in enumerate(problem.controls.names)})
        drift = ca.vertcat(*[e.to_casadi(env) for e in problem.sde.drift_expressions])
        f = ca.Function("f", [xs, us], [drift])
        lower, upper = problem.controls.lower, problem.controls.upper

        def rk4(x, u, h):
            for _ in range(options.rk_steps):
                k1 = f(x, u)
                k2 = f(x + h / 2 * k1, u)
                k3 = f(x + h / 2 * k2, u)
                k4 = f(x + h * k3, u)
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            return x

        levels = [np.array(c) for c in itertools.product(*[(lo, 0.5 * (lo + hi), hi)
                                                             for lo, hi in zip(lower, upper, strict=True)])]
        guesses = [(f"constant u={c.tolist()}", lambda x, c=c: c) for c in levels]
        guesses += [(f"policy {i}", g) for i, g in enumerate(guess_policies)]
        attempts = []
        best = None
        for label, control in guesses:
            T0, X0, U0 = _guess(problem, x0, control, options)
            opti = ca.Opti()
            X = opti.variable(n, N + 1)
            U = opti.variable(m, N)
            T = opti.variable()
            opti.minimize(T)
            h = T / (N * options.rk_steps)
            for k in range(N):
                opti.subject_to(X[:, k + 1] == rk4(X[:, k], U[:, k], h))
            opti.subject_to(X[:, 0] == x0)
            opti.subject_to(opti.bounded(lower.reshape(-1, 1), U, upper.reshape(-1, 1)))
            opti.subject_to(T >= 1e-6)
            for name, lo, hi in problem.target.bounds:
                d = grid.index(name)
                if grid.axes[d].periodic:
                    half = 0.5 * (hi - lo)
                    if half < math.pi:
                        opti.subject_to(ca.cos(X[d, N] - 0.5 * (lo + hi)) >= math.cos(half))
                else:
                    opti.subject_to(opti.bounded(lo, X[d, N], hi))
            for region in problem.avoid:
                d = grid.index(region.axis)
                # avoid = {x_d <= v} minus the target: the path keeps x_d >= v (and vice versa)
                if region.side == "le":
                    opti.subject_to(X[d, :] >= region.value)
                else:
                    opti.subject_to(X[d, :] <= region.value)
            opti.set_initial(X, X0)
            opti.set_initial(U, U0)
            opti.set_initial(T, T0)
            opti.solver("ipopt", {"print_time": False},
                        {"print_level": 0, "tol": options.tol, "max_iter": options.max_iter,
                         "sb": "yes"})
            try:
                sol = opti.solve()
                stats = sol.stats()
                values = (float(sol.value(T)), np.array(sol.value(X)).reshape(n, N + 1),
                          np.array(sol.value(U)).reshape(m, N))
            except RuntimeError as exc:  # IPOPT did not succeed: record its status, keep going
                stats = opti.stats()
                values = None
                stats.setdefault("return_status", str(exc).splitlines()[-1])
            status = stats.get("return_status", "unknown")
            attempt = {"guess": label, "guess_T": float(T0), "status": status,
                       "iterations": int(stats.get("iter_count", 0))}
            if values is not None and status in SUCCESS:
                attempt["T"] = values[0]
                if best is None or values[0] < best[0]:
                    best = (*values, stats)
            attempts.append(attempt)
        converged = [a for a in attempts if "T" in a]
        seconds = time.perf_counter() - start
        if best is None:
            return SolveResult(
                self.name, np.array(np.nan), None, sum(a["iterations"] for a in attempts), math.inf,
                seconds, FAILED,
                f"no initial guess converged ({', '.join(a['status'] for a in attempts)}); the target "
                "may be unreachable from x0, or try more intervals or another t_guess",
                info={"attempts": attempts, "converged_guesses": 0},
            )
        T_best, X_best, U_best, stats = best
        violation = _violation(problem, X_best)
        t = np.linspace(0.0, T_best, N + 1)
        return SolveResult(
            self.name, np.array(T_best), None, int(stats.get("iter_count", 0)), violation, seconds,
            CONVERGED,
            f"T* = {T_best:.6g}; {len(converged)} of {len(attempts)} initial guesses converged",
            info={"trajectory": {"t": t, "x": X_best, "u": U_best}, "attempts": attempts,
                  "converged_guesses": len(converged), "ipopt_status": stats.get("return_status")},
        )


def _violation(problem, X: np.ndarray) -> float:
    """Largest target or avoid violation of a trajectory (a check independent of IPOPT)."""
    worst = float(_target_distance(problem, X[:, -1:])[0])
    for region in problem.avoid:
        d = problem.grid.index(region.axis)
        gap = region.value - X[d] if region.side == "le" else X[d] - region.value
        worst = max(worst, float(np.max(gap)))
    return max(worst, 0.0)
