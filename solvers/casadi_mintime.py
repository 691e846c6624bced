"""``casadi-mintime``: deterministic (sigma = 0) minimum-time optimal control with CasADi + IPOPT.

The problem file's drift expressions compile to CasADi symbols through the same safe parser used for
the Markov chain, so one definition drives every solver. Formulation: free final time by time scaling
``t = T tau``, multiple shooting with RK4 on ``intervals`` pieces of piecewise-constant control,
control bounds from the control set's range.

- **Target.** The target box at the final node. A periodic axis is constrained on one branch,
  ``lo + 2 pi k <= x(T) <= hi + 2 pi k``, with ``k`` where the initial guess ends: the end condition
  is then linear, and cannot slide to another winding than the guess's.
- **Avoid sets.** A half-space ``x_d <= v`` is the linear ``x_d >= v`` at every node before the
  final one. A box holds at every RK4 sub-step before the final node (its corners could be cut
  between nodes); it is a smooth, conservative outside condition: with margins
  ``m_i`` (distance outside each face, in half-widths), ``logsumexp(kappa m) >= log(K)``, which
  implies ``max m_i >= 0``; it keeps the path out of the box, at most ``log(K) / kappa``
  half-widths further than needed.
- **Guesses.** Constant minimum, middle and maximum controls; a rollout of the problem's own
  sigma = 0 MCA policy on a coarse grid (solved from the same definition, cached per problem);
  and any ``guess_policies`` given. Each is solved; every distinct local optimum is reported.
- **Status.** ``converged`` only when the best value is confirmed: reached from two or more guesses,
  or within ``agree`` of the rollout's time, which is itself an upper bound (a feasible path).
  Otherwise ``uncertain``, with a message. A trajectory is re-integrated on a finer step to measure
  its target and avoid violations independently of IPOPT.

casadi is imported only here.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import replace

import numpy as np

from occtoolbox.core.checks import finite_points
from occtoolbox.definition.sets import Box, HalfSpace, union_contains
from occtoolbox.errors import ArgumentError, DimensionError
from occtoolbox.solving.options import MinTimeOptions
from occtoolbox.solving.registry import MinTimeSolver, register
from occtoolbox.solving.result import CONVERGED, FAILED, UNCERTAIN, SolveResult

SUCCESS = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
TWO_PI = 2.0 * math.pi


def _target_distance(problem, x: np.ndarray) -> np.ndarray:
    """How far states ``x`` (ndim, n) are from the target box, in units of each interval."""
    total = np.zeros(x.shape[1])
    for name, lo, hi in problem.target.bounds:
        d = problem.grid.index(name)
        axis = problem.grid.axes[d]
        width = max(hi - lo, axis.step)
        if axis.periodic:
            centre = 0.5 * (lo + hi)
            off = np.abs(np.mod(x[d] - centre + math.pi, TWO_PI) - math.pi) - 0.5 * (hi - lo)
        else:
            off = np.maximum(lo - x[d], x[d] - hi)
        total += np.maximum(off, 0.0) / width
    return total


def _box_margins(problem, region: Box, x, cos, h_floor: bool = True) -> list:
    """Distances outside each face of an avoid box, in half-widths (negative inside).

    ``x`` is a state vector of numbers or CasADi symbols and ``cos`` the matching cosine.
    """
    margins = []
    for name, lo, hi in region.bounds:
        d = problem.grid.index(name)
        axis = problem.grid.axes[d]
        half = 0.5 * (hi - lo)
        if axis.periodic:
            if half >= math.pi:
                continue  # the whole circle: inside along this axis everywhere
            scale = max(1.0 - math.cos(half), 1e-12)
            margins.append((math.cos(half) - cos(x[d] - 0.5 * (lo + hi))) / scale)
        else:
            h = max(half, axis.step) if h_floor else max(half, 1e-12)
            margins += [(lo - x[d]) / h, (x[d] - hi) / h]
    return margins


def _simulate(problem, x0: np.ndarray, control, options: MinTimeOptions):
    """Euler path of the feedback ``control(x, t) -> u`` over the horizon: states, controls, step."""
    steps = 2000
    h = options.horizon / steps
    xs = np.empty((x0.size, steps + 1))
    us = np.empty((problem.controls.values.shape[1], steps))
    xs[:, 0] = x0
    for k in range(steps):
        us[:, k] = np.clip(control(xs[:, k], k * h), problem.controls.lower,
                           problem.controls.upper)
        b, _ = problem.sde.evaluate(xs[:, k:k + 1], us[:, k])
        xs[:, k + 1] = xs[:, k] + h * b[:, 0]
    return xs, us, h


def _guess(problem, path, options: MinTimeOptions, window=None):
    """An initial guess from a simulated ``path``: it ends where the path enters the target, or
    else where it is nearest the target (within ``window``, a time interval, if given).

    Returns the final-time guess, the states and controls at the shooting nodes, and the time at
    which the path enters the target (``None`` if it does not within the horizon).
    """
    xs, us, h = path
    steps = us.shape[1]
    with np.errstate(invalid="ignore"):
        dist = _target_distance(problem, xs)
    dist[~np.all(np.isfinite(xs), axis=0)] = np.inf
    t = np.arange(steps + 1) * h
    if window is not None:
        entered_at = np.flatnonzero(dist == 0.0)
        outside = (t < window[0]) | (t > window[1])
        if entered_at.size:  # a path that enters the target ends there, whenever it does
            outside[entered_at[0]] = False
        dist[outside] = np.inf
    dist[0] = np.inf
    k = max(int(np.argmin(dist)), 1)
    entered = k * h if dist[k] == 0.0 else None
    T = options.t_guess or k * h
    idx = np.linspace(0, k, options.intervals + 1).round().astype(int)
    return T, xs[:, idx], us[:, np.minimum(idx[:-1], steps - 1)], entered


# ----------------------------------------------------------------------------- rollout guess
_ROLLOUTS: dict[tuple, tuple] = {}


def coarse_deterministic(problem, states: int):
    """The problem with sigma = 0 on a grid coarsened by a power of two, to about ``states``.

    Halving (periodic axes whose count is even, bounded axes to ``ceil(n / 2)``) keeps grids the
    multigrid solvers coarsen well. An axis keeps a step no wider than the target's extent along it
    (so the target holds grid nodes). Returns ``None`` if the coarse target holds no grid state.
    """
    from occtoolbox.definition.dynamics import SDE
    from occtoolbox.definition.expressions import parse
    from occtoolbox.definition.grid import Grid
    from occtoolbox.definition.scheme import Scheme

    grid = problem.grid
    widths = {name: hi - lo for name, lo, hi in problem.target.bounds}

    def halved(axis):
        # floors keep a policy worth rolling out: 16 headings (22.5 degrees), 9 nodes
        if axis.periodic:
            n = axis.n // 2 if axis.n % 2 == 0 and axis.n >= 32 else axis.n
        else:
            n = (axis.n + 1) // 2 if axis.n >= 17 else axis.n
        width = widths.get(axis.name)
        step = (axis.hi - axis.lo) / (n if axis.periodic else n - 1)
        if width is not None and step > width + 1e-12:
            return axis  # a coarser step would step over the target
        return replace(axis, n=n)

    axes, best = grid.axes, grid.axes
    while True:
        nxt = tuple(halved(a) for a in axes)
        if nxt == axes:
            break
        axes = nxt
        size = math.prod(a.n for a in axes)
        if abs(math.log(size / states)) < abs(math.log(math.prod(a.n for a in best) / states)):
            best = axes
        if size < states:
            break
    zero = parse("0", ())
    sde = SDE.from_expressions(grid.names, problem.controls.names, problem.sde.drift_expressions,
                               (zero,) * grid.ndim, problem.sde.params)
    # the upwind chain whatever the problem's scheme: a rough policy is all a warm start needs, and
    # value iteration on the semi-Lagrangian chain took 5 times longer (77 s against 15 s for the
    # box-avoid test of tests/test_mintime.py)
    coarse = problem.with_(grid=Grid(best), sde=sde, name=f"{problem.name}-rollout",
                           definition=None, scheme=Scheme(precision=problem.scheme.precision))
    return coarse if coarse.target_mask.any() else None


def rollout_policy(problem, states: int):
    """Feedback ``u(x)`` of the sigma = 0 MCA controller on a coarse grid, and what was solved.

    Cached per (problem, states). Returns ``(None, note)`` when no such policy can be built.
    """
    from occtoolbox.solving.options import SolveOptions
    from occtoolbox.solving.registry import get_solver

    key = (problem.hash, states)
    if key in _ROLLOUTS:
        return _ROLLOUTS[key]
    from occtoolbox.errors import OcctError

    start = time.perf_counter()
    coarse = coarse_deterministic(problem, states)
    if coarse is None:
        result = (None, {"note": "no rollout: a coarse grid's target holds no grid state"})
        _ROLLOUTS[key] = result
        return result
    try:
        # Gauss-Seidel value iteration: robust where a policy never reaches the target, which
        # deterministic chains have plenty of (policy iteration needs proper policies)
        res = get_solver("mca-vi").solve(coarse, options=SolveOptions(
            tol=1e-4, max_iterations=100_000, on_failure="ignore"))
    except OcctError as exc:  # no chain without noise (e.g. a state that cannot move): say so
        result = (None, {"note": f"no rollout: the sigma = 0 chain cannot be built ({exc})"})
    else:
        tables = coarse.controls.values[res.policy].T  # (controls, states)

        def policy(x, t=0.0, grid=coarse.grid, tables=tables):
            return np.array([grid.interpolate(table, x)[0] for table in tables])

        result = (policy, {"states": coarse.grid.size, "shape": list(coarse.grid.shape),
                           "hjb_status": res.status, "seconds": round(time.perf_counter() - start, 3)})
    _ROLLOUTS[key] = result
    return result


def _refuse_start_in_sets(problem, x0: np.ndarray) -> None:
    """A start in the avoid set has no minimum time that avoids it (the path constraints would be
    violated at t = 0, and IPOPT can still report a solution); one in the target has T* = 0."""
    point = x0.reshape(-1, 1)
    where = ", ".join(f"{a.name}={float(a.to_display(x0[d])):.6g}{' ' + a.units if a.units else ''}"
                      for d, a in enumerate(problem.grid.axes))
    if problem.target is not None and problem.target.contains(problem.grid, point)[0]:
        raise ArgumentError(f"the start {where} lies in the target: its minimum time is 0; give a "
                            "start outside the target")
    if problem.avoid and union_contains(problem.avoid, problem.grid, point)[0]:
        raise ArgumentError(f"the start {where} lies in the avoid set, so no path from it avoids "
                            "the set; give a start outside the [[avoid]] regions")


@register
class CasadiMinTime(MinTimeSolver):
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
        if any(not isinstance(r, (HalfSpace, Box)) for r in problem.avoid):
            return False, "casadi-mintime supports half-space and box avoid sets only"
        return True, ""

    def solve(self, problem, x0, *, options: MinTimeOptions | None = None,
              guess_policies=()) -> SolveResult:
        """Minimum time from ``x0`` (internal units).

        ``guess_policies`` adds initial guesses from feedback laws ``u = policy(x)``, for example an
        MCA controller's ``control``; the constant-control guesses, and unless
        ``options.rollout`` is off the coarse MCA rollout, are always tried as well.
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
        _refuse_start_in_sets(problem, x0)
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
            """The interval's end state and its RK4 sub-step states."""
            inner = []
            for _ in range(options.rk_steps):
                k1 = f(x, u)
                k2 = f(x + h / 2 * k1, u)
                k3 = f(x + h / 2 * k2, u)
                k4 = f(x + h * k3, u)
                x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                inner.append(x)
            return x, inner[:-1]

        levels = [np.array(c) for c in itertools.product(*[(lo, 0.5 * (lo + hi), hi)
                                                             for lo, hi in zip(lower, upper, strict=True)])]
        middle = 0.5 * (lower + upper)
        guesses = [(f"constant u={c.tolist()}", lambda x, t, c=c: c) for c in levels]
        rollout = {"T": None}
        if options.rollout:
            policy, info = rollout_policy(problem, options.rollout_states)
            rollout.update(info)
            if policy is not None:
                guesses.append((f"rollout of the sigma=0 MCA policy ({info['states']:,} states)",
                                policy))
        guesses += [(f"policy {i}", lambda x, t, g=g: g(x)) for i, g in enumerate(guess_policies)]
        # A control held at an extreme, then the middle one (turn, then go straight): the shape of
        # many minimum-time paths, with switch times spread over the time the rollout needs (or
        # the longest constant guess, without a rollout).
        paths = {label: _simulate(problem, x0, g, options) for label, g in guesses}
        ends = [_guess(problem, paths[label], options) for label, _ in guesses]
        T_ref = next((e[3] for e, (label, _) in zip(ends, guesses, strict=True)
                      if label.startswith("rollout") and e[3] is not None), None)
        # guesses that never enter the target end where they come nearest it, but not at the start
        # and not after circling for the whole horizon: within [T_ref / 4, 2 T_ref]
        window = (0.25 * T_ref, 2.0 * T_ref) if T_ref else (0.0, options.horizon)
        T_ref = T_ref or max(e[0] for e in ends)
        for c in levels:
            if np.array_equal(c, middle):
                continue
            for frac in options.switch_fractions:
                guesses.append((f"u={c.tolist()} until t={frac * T_ref:.4g}, then {middle.tolist()}",
                                lambda x, t, c=c, tau=frac * T_ref: c if t < tau else middle))
        boxes = any(isinstance(r, Box) for r in problem.avoid)
        kappas = (options.sharpness / 20, options.sharpness) if boxes else (options.sharpness,)
        periodic_target = [name for name, lo, hi in problem.target.bounds
                           if grid.axes[grid.index(name)].periodic and hi - lo < TWO_PI]

        def solve_nlp(label, X0, U0, T0, branches, max_iter=options.max_iter):
            """One NLP from the initial guess (X0, U0, T0), its periodic end conditions on
            ``branches`` (windings per periodic target axis)."""
            opti = ca.Opti()
            kappa = opti.parameter()
            X = opti.variable(n, N + 1)
            U = opti.variable(m, N)
            T = opti.variable()
            opti.minimize(T)
            h = T / (N * options.rk_steps)
            path = []  # the RK4 sub-step states before the final node, where boxes must hold
            for k in range(N):
                end, inner = rk4(X[:, k], U[:, k], h)
                opti.subject_to(X[:, k + 1] == end)
                path += ([X[:, k]] if k else []) + inner
            opti.subject_to(X[:, 0] == x0)
            opti.subject_to(opti.bounded(lower.reshape(-1, 1), U, upper.reshape(-1, 1)))
            opti.subject_to(T >= 1e-6)
            for name, lo, hi in problem.target.bounds:
                d = grid.index(name)
                if name in branches:  # linear on one winding of the circle
                    k = branches[name]
                    opti.subject_to(opti.bounded(lo + TWO_PI * k, X[d, N], hi + TWO_PI * k))
                elif not grid.axes[d].periodic:
                    opti.subject_to(opti.bounded(lo, X[d, N], hi))
            for region in problem.avoid:
                if isinstance(region, HalfSpace):
                    d = grid.index(region.axis)
                    # avoid = {x_d <= v} minus the target: the path keeps x_d >= v (and vice
                    # versa), at the nodes; a half-space has no corner to cut between them, and
                    # the re-integration measures what remains
                    nodes = X[d, 1:N]
                    opti.subject_to(nodes >= region.value if region.side == "le"
                                    else nodes <= region.value)
                    continue
                for x in path:
                    margins = _box_margins(problem, region, x, ca.cos)
                    opti.subject_to(ca.logsumexp(kappa * ca.vertcat(*margins))
                                    >= math.log(len(margins)))
            opti.set_initial(X, X0)
            opti.set_initial(U, U0)
            opti.set_initial(T, T0)
            opti.solver("ipopt", {"print_time": False},
                        {"print_level": 0, "tol": options.tol, "max_iter": max_iter, "sb": "yes"})
            try:
                # A sharp box condition is far from convex near the corners: solve a soft one
                # first and sharpen from its solution (continuation in kappa).
                for sharp in kappas:
                    opti.set_value(kappa, sharp)
                    sol = opti.solve()
                    opti.set_initial(sol.value_variables())
                stats = sol.stats()
                values = (float(sol.value(T)), np.array(sol.value(X)).reshape(n, N + 1),
                          np.array(sol.value(U)).reshape(m, N))
            except RuntimeError as exc:  # IPOPT did not succeed: record its status, keep going
                stats = opti.stats()
                values = None
                stats.setdefault("return_status", str(exc).splitlines()[-1])
            status = stats.get("return_status", "unknown")
            attempt = {"guess": label, "guess_T": float(T0), "status": status,
                       "iterations": int(stats.get("iter_count", 0)), "branch": dict(branches)}
            if values is not None and status in SUCCESS:
                attempt["T"] = values[0]
                return attempt, (*values, stats)
            return attempt, None

        def end_branches(X_end):
            out = {}
            for name, lo, hi in problem.target.bounds:
                if name in periodic_target:
                    d = grid.index(name)
                    out[name] = int(round((X_end[d] - 0.5 * (lo + hi)) / TWO_PI))
            return out

        attempts = []
        best = None
        for label, control in guesses:
            if label not in paths:  # the switch guesses, simulated once here
                paths[label] = _simulate(problem, x0, control, options)
            T0, X0, U0, entered = _guess(problem, paths[label], options, window)
            if label.startswith("rollout"):
                rollout["T"] = entered
                if entered is None:
                    rollout["note"] = "the rollout's path does not enter the target"
            attempt, values = solve_nlp(label, X0, U0, T0, end_branches(X0[:, -1]))
            attempts.append(attempt)
            if values is not None and (best is None or values[0] < best[0]):
                best = values
        # The best path on each neighbouring winding of every periodic end condition: a guess
        # can end one turn off the optimum's winding, and no guess above would then reach it.
        tried = {tuple(sorted(a["branch"].items())) for a in attempts if "T" in a}
        while best is not None:
            home = end_branches(best[1][:, -1])
            improved = False
            # each axis one turn either way, and all together (angles a control turns alike,
            # such as a bearing and a relative heading, wind together)
            moves = [((name,), step) for name in periodic_target for step in (-1, 1)]
            if len(periodic_target) > 1:
                moves += [(tuple(periodic_target), step) for step in (-1, 1)]
            for names, step in moves:
                branches = dict(home, **{name: home[name] + step for name in names})
                key = tuple(sorted(branches.items()))
                if key in tried:
                    continue
                tried.add(key)
                # from the best path, a nearby optimum on the new winding converges fast; one
                # that does not is rarely worth IPOPT's restoration phase
                attempt, values = solve_nlp(f"best path, {'+'.join(names)} winding {step:+d}",
                                            best[1], best[2], best[0], branches,
                                            max_iter=min(options.max_iter, 300))
                attempts.append(attempt)
                if values is not None and values[0] < best[0] * (1.0 - options.same):
                    best, improved = values, True
            if not improved:
                break
        optima = local_optima(attempts, options.same)
        seconds = time.perf_counter() - start
        info = {"attempts": attempts, "converged_guesses": sum("T" in a for a in attempts),
                "local_optima": optima, "rollout": rollout}
        if best is None:
            return SolveResult(
                self.name, np.array(np.nan), None, sum(a["iterations"] for a in attempts), math.inf,
                seconds, FAILED,
                f"no initial guess converged ({', '.join(a['status'] for a in attempts)}); the target "
                "may be unreachable from x0, or try more intervals or another t_guess", info=info)
        T_best, X_best, U_best, stats = best
        violation = _violation(problem, resimulate(problem, x0, T_best, U_best))
        status, message = _confirm(T_best, optima, rollout["T"], options)
        info.update(trajectory={"t": np.linspace(0.0, T_best, N + 1), "x": X_best, "u": U_best},
                    ipopt_status=stats.get("return_status"))
        return SolveResult(self.name, np.array(T_best), None, int(stats.get("iter_count", 0)),
                           violation, seconds, status, message, info=info)


def local_optima(attempts: list[dict], same: float) -> list[dict]:
    """Distinct optimal values among the converged attempts, best first, with the guesses that
    reached each (values within ``same``, relative, of a group's best count as that optimum)."""
    found = sorted((a["T"], a["guess"]) for a in attempts if "T" in a)
    optima: list[dict] = []
    for T, guess in found:
        if optima and T <= optima[-1]["T"] * (1.0 + same):
            optima[-1]["guesses"].append(guess)
        else:
            optima.append({"T": T, "guesses": [guess]})
    return optima


def _confirm(T_best: float, optima: list[dict], T_rollout: float | None,
             options: MinTimeOptions) -> tuple[str, str]:
    """``converged`` with why, or ``uncertain`` with what to do."""
    reached = len(optima[0]["guesses"])
    roll = "no rollout time" if T_rollout is None else \
        f"the rollout reaches the target at {T_rollout:.6g}"
    head = f"T* = {T_best:.6g}, from {reached} of {sum(len(o['guesses']) for o in optima)} " \
           f"converged guesses; {len(optima)} local optim{'um' if len(optima) == 1 else 'a'}; {roll}"
    if T_rollout is not None and T_rollout < T_best * (1.0 - options.agree):
        return UNCERTAIN, (f"{head}. The rollout is faster than every optimum found, so the NLP "
                           "missed the global one: try more intervals, or a guess policy near the "
                           "rollout's path")
    if T_rollout is not None and abs(T_rollout - T_best) <= options.agree * T_best:
        return CONVERGED, f"{head} (within {options.agree:.0%}): confirmed"
    if reached >= 2:
        return CONVERGED, f"{head}: confirmed by {reached} guesses"
    return UNCERTAIN, (f"{head}. Only one guess reached the best value and the rollout does not "
                       "confirm it, so it may be a local optimum: add guess_policies, or a finer "
                       "rollout (rollout_states)")


def resimulate(problem, x0, T: float, U: np.ndarray, substeps: int = 16):
    """States of the piecewise-constant control ``U`` (m, N) from ``x0`` over ``[0, T]``, with RK4
    on ``substeps`` steps per interval (finer than the NLP's), at every step: (ndim, N*substeps+1)."""
    N = U.shape[1]
    h = T / (N * substeps)
    path = [np.asarray(x0, dtype=float)]
    x = path[0].reshape(-1, 1)

    def f(y, u):
        return problem.sde.evaluate(y, u)[0]

    for k in range(N):
        u = U[:, k]
        for _ in range(substeps):
            k1 = f(x, u)
            k2 = f(x + h / 2 * k1, u)
            k3 = f(x + h / 2 * k2, u)
            k4 = f(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            path.append(x[:, 0].copy())
    return np.stack(path, axis=1)


def _violation(problem, path: np.ndarray) -> float:
    """Largest target violation at the end of ``path`` and avoid violation along it (in axis units,
    exact, non-smooth): a check independent of IPOPT."""
    worst = float(_target_distance(problem, path[:, -1:])[0])
    inner = path[:, :-1]
    for region in problem.avoid:
        if isinstance(region, HalfSpace):
            d = problem.grid.index(region.axis)
            gap = region.value - inner[d] if region.side == "le" else inner[d] - region.value
            worst = max(worst, float(np.max(gap, initial=0.0)))
        else:
            margins = np.stack(_box_margins(problem, region, inner, np.cos, h_floor=False))
            depth = -np.max(margins, axis=0)  # > 0 inside the box, in half-widths
            worst = max(worst, float(np.max(depth, initial=0.0)))
    return max(worst, 0.0)
