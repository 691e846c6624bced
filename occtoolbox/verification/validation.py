"""Cross-solver validation: independent methods must agree on reference problems.

Each case compares a solver against a reference that does not share its numerics: a closed form,
another solver (CasADi/IPOPT, an LP, python-control's Riccati solver), or OMPL's Dubins distance.
Tolerances are fixed here, before the run, from the order of the method; they are printed with every
row. See docs/validation.md.
"""

from __future__ import annotations

import importlib.util
import itertools
import math
from dataclasses import dataclass, field

import numpy as np

from occtoolbox.core._io import new_figure, save_figure
from occtoolbox.definition.problem_file import problem_from_dict, read_toml
from occtoolbox.problems import path as shipped
from occtoolbox.solving.registry import get_solver


@dataclass
class Check:
    case: str
    quantity: str
    reference: str
    reference_value: float | None
    solver: str
    value: float | None
    error: float | None
    tol: str
    passed: bool | None  # None: skipped
    note: str = ""

    def row(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass
class Report:
    checks: list[Check] = field(default_factory=list)
    convergence: dict = field(default_factory=dict)  # for the MCA vs CasADi plot

    @property
    def passed(self) -> bool:
        return all(c.passed is not False for c in self.checks)


def _installed(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def _skip(case, quantity, reference, solver, why) -> Check:
    return Check(case, quantity, reference, None, solver, None, None, "-", None, why)


def _opts(tol, **kw):
    from occtoolbox.solving.options import SolveOptions

    return SolveOptions(tol=tol, max_iterations=kw.pop("max_iterations", 1_000_000),
                        on_failure="ignore", **kw)


def _variant(name: str, **edits) -> dict:
    data = read_toml(shipped(name))
    for key, value in edits.items():
        *path, last = key.split(".")
        node = data
        for p in path:
            node = node[int(p)] if p.isdigit() else node[p]
        node[last] = value
    return data


def _order(hs, errors) -> float:
    return float(np.polyfit(np.log(hs), np.log(np.abs(errors)), 1)[0])


# --------------------------------------------------------------------------- cases
def brownian_case(quick: bool) -> list[Check]:
    """1-D controlled Brownian exit time: closed form, VI, PI, LP and Kolmogorov."""
    case = "brownian exit 1-D"
    problem = problem_from_dict(read_toml(shipped("brownian_exit_1d.toml")))
    x = problem.coordinates[0]
    m, k, L = 1.0, 2.0, 2.0
    exact = (L - x) / m - (np.exp(-k * x) - np.exp(-k * L)) / (m * k)
    vi = get_solver("mca-vi").solve(problem, options=_opts(1e-10))
    pi = get_solver("mca-pi").solve(problem, options=_opts(1e-10))
    bk = get_solver("kolmogorov").solve(problem, policy=pi.policy, options=_opts(1e-12))
    h = problem.grid.steps[0]
    checks = [
        Check(case, "max |V - U_exact| (h = 0.05)", "closed form", float(exact.max()), "mca-vi",
              float(vi.value.max()), float(np.abs(vi.value - exact).max()), "0.01 (first order, 0.2 h)",
              bool(np.abs(vi.value - exact).max() <= 0.2 * h)),
        Check(case, "max |U - U_exact|", "closed form", float(exact.max()), "kolmogorov",
              float(bk.value.max()), float(np.abs(bk.value - exact).max()), "0.01 (first order, 0.2 h)",
              bool(np.abs(bk.value - exact).max() <= 0.2 * h)),
        Check(case, "max |V_pi - V_vi|", "mca-vi", float(vi.value.max()), "mca-pi",
              float(pi.value.max()), float(np.abs(pi.value - vi.value).max()), "error bounds 1e-10",
              bool(np.abs(pi.value - vi.value).max() <= 2e-10)),
    ]
    if _installed("cvxpy"):
        lp = get_solver("mca-lp").solve(problem, options=_opts(1e-8))
        err = float(np.abs(lp.value - vi.value).max())
        checks.append(Check(case, "max |V_lp - V_vi|", "mca-vi", float(vi.value.max()), "mca-lp",
                            float(lp.value.max()), err, "1e-6 (LP solver tolerance)",
                            bool(lp.success and err <= 1e-6)))
    else:
        checks.append(_skip(case, "max |V_lp - V_vi|", "mca-vi", "mca-lp",
                            "cvxpy not installed: pip install 'occtoolbox[lp]'"))
    ns = (21, 41, 81) if quick else (21, 41, 81, 161)
    hs, errs = [], []
    for n in ns:
        p = problem_from_dict(_variant("brownian_exit_1d.toml", **{"axis.0.n": n}))
        v = get_solver("mca-pi").solve(p, options=_opts(1e-10)).value
        xs = p.coordinates[0]
        hs.append(p.grid.steps[0])
        errs.append(np.abs(v - ((L - xs) / m - (np.exp(-k * xs) - np.exp(-k * L)) / (m * k))).max())
    order = _order(hs, errs)
    checks.append(Check(case, f"observed order, n = {ns}", "theory", 1.0, "mca-pi", order,
                        abs(order - 1.0), "|order - 1| <= 0.15", abs(order - 1.0) <= 0.15))
    return checks


def lqr_case(quick: bool) -> list[Check]:
    """Discounted LQ regulator: Richardson-extrapolated MCA against python-control's Riccati."""
    case = "LQR 2-D, discounted"
    if not _installed("control"):
        return [_skip(case, "V near the origin", "control.care", "mca-pi",
                      "python-control not installed: pip install control")]
    import control

    data = read_toml(shipped("lqr_2d.toml"))
    beta = data["costs"]["discount"]
    s = data["parameters"]["s"]
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    P, _, _ = control.care(A - 0.5 * beta * np.eye(2), B, np.eye(2), np.eye(1))
    ns = (31, 61) if quick else (61, 121)
    values, hs = [], []
    probe = np.array(np.meshgrid(np.linspace(-0.5, 0.5, 5), np.linspace(-0.5, 0.5, 5))).reshape(2, -1)
    exact = np.einsum("in,ij,jn->n", probe, P, probe) + s**2 * P[1, 1] / beta
    for n in ns:
        p = problem_from_dict(_variant("lqr_2d.toml", **{"axis.0.n": n, "axis.1.n": n}))
        v = get_solver("mca-pi").solve(p, options=_opts(1e-8)).value
        values.append(p.grid.interpolate(v, probe))
        hs.append(float(p.grid.steps[0]))
    richardson = 2 * values[1] - values[0]
    err_r = float(np.abs(richardson - exact).max())
    errs = [float(np.abs(v - exact).max()) for v in values]
    order = _order(hs, errs)
    tol = hs[0] ** 2
    return [
        Check(case, f"max |V - V_riccati|, |x|,|v| <= 0.5, h = {hs[1]:g}", "control.care",
              float(exact.max()), "mca-pi", float(values[1].max()), errs[1], "(reported: first order)",
              None, "plain MCA value; see the extrapolated row"),
        Check(case, "Richardson 2V_{h/2} - V_h near the origin", "control.care", float(exact.max()),
              "mca-pi", float(richardson.max()), err_r, f"h^2 = {tol:g}", err_r <= tol),
        Check(case, f"observed order, h = {hs}", "theory", 1.0, "mca-pi", order, abs(order - 1.0),
              "|order - 1| <= 0.3", abs(order - 1.0) <= 0.3),
    ]


def _di_exact(x: float, v: float) -> float:
    if x > -v * abs(v) / 2:
        return v + 2 * math.sqrt(v * v / 2 + x)
    return -v + 2 * math.sqrt(v * v / 2 - x)


DI_STATES = ((0.5, 0.2), (-0.6, 0.3), (0.3, -0.8))


def double_integrator_case(quick: bool) -> list[Check]:
    """Double-integrator minimum time: CasADi vs closed form; MCA (small sigma) vs CasADi."""
    case = "double integrator"
    checks = []
    if not _installed("casadi"):
        return [_skip(case, "T*", "closed form", "casadi-mintime",
                      "casadi not installed: pip install 'occtoolbox[casadi]'")]
    mintime = get_solver("casadi-mintime")
    point = problem_from_dict(_variant("double_integrator_2d.toml", target={"x": [0, 0], "v": [0, 0]}))
    for x0 in DI_STATES:
        r = mintime.solve(point, x0=np.array(x0))
        ref = _di_exact(*x0)
        err = abs(float(r.value) - ref) if r.success else None
        checks.append(Check(case, f"T* from (x, v) = {x0}, point target", "closed form", ref,
                            "casadi-mintime", float(r.value), err, "1e-3 (piecewise-constant u)",
                            bool(r.success and err <= 1e-3), r.message))
    box = {"x": [-0.1, 0.1], "v": [-0.1, 0.1]}
    boxed = problem_from_dict(_variant("double_integrator_2d.toml", target=box))
    refs = [float(mintime.solve(boxed, x0=np.array(x0)).value) for x0 in DI_STATES]
    ns = (41, 81, 161) if quick else (41, 81, 161, 321)
    errs, hs = [], []
    for n in ns:
        p = problem_from_dict(_variant("double_integrator_2d.toml", target=box,
                                       **{"axis.0.n": n, "axis.1.n": n, "parameters.sigma": 0.01}))
        v = get_solver("mca-pi").solve(p, options=_opts(1e-6)).value
        vals = [p.grid.interpolate(v, np.array(x0))[0] for x0 in DI_STATES]
        errs.append(float(max(abs(a - b) for a, b in zip(vals, refs, strict=True))))
        hs.append(p.grid.steps[0])
    order = _order(hs, errs)
    monotone = all(b < a for a, b in itertools.pairwise(errs))
    checks.append(Check(case, f"MCA (sigma = 0.01, |x|,|v| <= 0.1 box) max error, n = {ns}",
                        "casadi-mintime (same box)", max(refs), "mca-pi", None, errs[-1],
                        "decreasing, order >= 0.4 (value is Holder-1/2: order 1/2)",
                        bool(monotone and order >= 0.4),
                        f"errors {[round(float(e), 4) for e in errs]}, order {order:.2f}"))
    return checks


DUBINS_POINTS = ((10.0, 5.0), (-6.0, 8.0), (3.0, -12.0))


def dubins_cs_length(px: float, py: float, rho: float) -> float:
    """Shortest CS path from (0, 0, heading 0) to a point outside both turning circles."""
    best = math.inf
    for sign in (1.0, -1.0):  # left, right turn (mirror y)
        qx, qy = px, sign * py
        cx, cy = 0.0, rho
        d = math.hypot(qx - cx, qy - cy)
        if d < rho:
            continue
        tangent = math.sqrt(d * d - rho * rho)
        # counter-clockwise from the start point (angle -pi/2 about the centre) to the tangent point
        psi = math.atan2(qy - cy, qx - cx) - math.acos(rho / d)
        arc = (psi + math.pi / 2) % (2 * math.pi)
        best = min(best, rho * arc + tangent)
    return best


def dubins_case(quick: bool) -> list[Check]:
    case = "Dubins point, free heading"
    data = read_toml(shipped("dubins_point.toml"))
    speed = data["parameters"]["v"]
    rho = speed / data["control"][0]["hi"]
    checks = []
    have_casadi, have_ompl = _installed("casadi"), _installed("ompl")
    for px, py in DUBINS_POINTS:
        cs = dubins_cs_length(px, py, rho) / speed
        if have_ompl:
            ref = ompl_free_heading_distance(px, py, rho) / speed
            checks.append(Check(case, f"shortest path to {(px, py)}", "closed-form CS", cs, "ompl",
                                ref, abs(ref - cs), "1e-6 relative", abs(ref - cs) <= 1e-6 * cs))
        else:
            checks.append(_skip(case, f"shortest path to {(px, py)}", "closed-form CS", "ompl",
                                "ompl not installed: pip install ompl"))
        if have_casadi:
            p = problem_from_dict(_variant("dubins_point.toml", target={"x": [px, px], "y": [py, py]}))
            w_max = data["control"][0]["hi"]

            def pursuit(x, px=px, py=py, w_max=w_max):
                # turn toward the point at the full rate, then fly straight: a sensible extra guess
                err = (math.atan2(py - x[1], px - x[0]) - x[2] + math.pi) % (2 * math.pi) - math.pi
                return np.array([np.clip(4.0 * err, -w_max, w_max)])

            r = get_solver("casadi-mintime").solve(p, x0=np.zeros(3), guess_policies=[pursuit])
            # the value against the closed form, whatever the status says (an "uncertain" that
            # is right is conservative; a "converged" that is wrong fails here)
            err = abs(float(r.value) - cs) if np.isfinite(r.value) else None
            checks.append(Check(case, f"T* to {(px, py)}", "closed-form CS", cs, "casadi-mintime",
                                float(r.value), err, "1e-3 relative (discretisation)",
                                bool(err is not None and err <= 1e-3 * cs),
                                f"status {r.status}: {r.message}"))
        else:
            checks.append(_skip(case, f"T* to {(px, py)}", "closed-form CS", "casadi-mintime",
                                "casadi not installed"))
    return checks


def ompl_free_heading_distance(px: float, py: float, rho: float) -> float:
    """OMPL's Dubins distance from (0, 0, 0) to (px, py, theta), minimised over theta."""
    from ompl import base as ob
    from scipy.optimize import minimize_scalar

    space = ob.DubinsStateSpace(rho)
    a, b = space.allocState(), space.allocState()
    a.setX(0.0)
    a.setY(0.0)
    a.setYaw(0.0)
    b.setX(px)
    b.setY(py)

    def dist(theta: float) -> float:
        b.setYaw(float(theta))
        return space.distance(a, b)

    grid = np.linspace(-math.pi, math.pi, 721)
    k = int(np.argmin([dist(t) for t in grid]))
    res = minimize_scalar(dist, bounds=(grid[max(k - 1, 0)], grid[min(k + 1, 720)]), method="bounded",
                          options={"xatol": 1e-10})
    return float(res.fun)


def ompl_intercept_time(x0, v_a: float, u_max: float, target, r_avoid: float):
    """Minimum time of the Dubins pursuer to the tail sector of a *stationary* vehicle (v_G = 0).

    The vehicle sits at ``r0 (cos phi0, sin phi0)`` with heading ``alpha0`` (``x0 = (r0, phi0,
    alpha0)``), the pursuer at the origin heading 0. Every final relative state ``(r, phi, alpha)``
    of the target box fixes a pursuer pose, and OMPL's Dubins distance (turning radius
    ``v_a / u_max``) to it is minimised over the box: a dense grid, then bounded Powell from the
    20 best grid points. Returns the time and the path's least distance to the vehicle before the
    end (if under ``r_avoid`` the path crosses the avoid set and the time is only a lower bound).
    """
    from ompl import base as ob
    from scipy.optimize import minimize

    r0, phi0, alpha0 = (float(v) for v in x0)
    space = ob.DubinsStateSpace(v_a / u_max)
    a, b, c = space.allocState(), space.allocState(), space.allocState()
    a.setX(0.0)
    a.setY(0.0)
    a.setYaw(0.0)
    gx, gy = r0 * math.cos(phi0), r0 * math.sin(phi0)
    lo = np.array([target[0][0], target[1][0], target[2][0]])
    hi = np.array([target[0][1], target[1][1], target[2][1]])

    def pose(z):
        r, phi, alpha = np.clip(z, lo, hi)
        heading = alpha0 - alpha
        b.setX(gx - r * math.cos(heading + phi))
        b.setY(gy - r * math.sin(heading + phi))
        b.setYaw(heading)

    def dist(z):
        pose(z)
        return space.distance(a, b)

    axes = [np.linspace(lo[d], hi[d], k) for d, k in enumerate((21, 41, 81))]
    points = np.array(np.meshgrid(*axes, indexing="ij")).reshape(3, -1).T
    values = np.array([dist(z) for z in points])
    best = min((minimize(dist, points[i], method="Powell", bounds=list(zip(lo, hi, strict=True)),
                         options={"xtol": 1e-10, "ftol": 1e-13})
                for i in np.argsort(values)[:20]), key=lambda res: res.fun)
    length = min(best.fun, values.min())
    pose(best.x if best.fun <= values.min() else points[int(np.argmin(values))])
    clear = math.inf
    for s_ in np.linspace(0.0, 1.0, 2001)[:-1]:
        space.interpolate(a, b, float(s_), c)
        clear = min(clear, math.hypot(c.getX() - gx, c.getY() - gy))
    return length / v_a, clear


def dubins_intercept_states(count: int, seed_: int = 2026) -> list[tuple[float, float, float]]:
    """Random initial relative states (r0 in [30, 200], angles uniform), seeded."""
    rng = np.random.default_rng(seed_)
    return [(float(rng.uniform(30, 200)), float(rng.uniform(-math.pi, math.pi)),
             float(rng.uniform(-math.pi, math.pi))) for _ in range(count)]


def dubins_intercept_case(quick: bool, count: int | None = None) -> list[Check]:
    """casadi-mintime on the paper's intercept with a stationary vehicle (v_G = 0, sigma = 0),
    against OMPL's Dubins shortest paths to the tail sector. A check passes when the value is never
    below the shortest path (an infeasible path would be) and within 0.5% of it, or, where it
    missed the optimum, when its status says ``uncertain``; the note names every miss."""
    case = "Dubins intercept, v_G = 0"
    if not (_installed("casadi") and _installed("ompl")):
        return [_skip(case, "T*", "ompl", "casadi-mintime", "needs casadi and ompl: pip install "
                      "casadi ompl")]
    data = _variant("multi_vehicle_intercept.toml", **{"parameters.sigma": 0.0,
                                                       "parameters.v_G": 0.0})
    problem = problem_from_dict(data)
    params = problem.sde.params
    target = [(lo, hi) for _, lo, hi in problem.target.bounds]
    r_avoid = problem.avoid[0].value
    solver = get_solver("casadi-mintime")
    checks = []
    for x0 in dubins_intercept_states(count or (3 if quick else 30)):
        ref, clear = ompl_intercept_time(x0, float(params["v_A"]), float(problem.controls.upper[0]),
                                         target, r_avoid)
        r = solver.solve(problem, x0=np.array(x0))
        T = float(r.value)
        err = (T - ref) / ref
        exact = clear >= r_avoid - 1e-9
        within = err <= 5e-3 or not exact
        # the contract: never below the shortest path, and within 0.5% of it unless the result
        # says it may be a local optimum
        ok = bool(np.isfinite(T) and err >= -5e-3 and (within or r.status == "uncertain"))
        state = f"({x0[0]:.1f}, {math.degrees(x0[1]):.1f}, {math.degrees(x0[2]):.1f})"
        missed = "" if within else f"MISSED the optimum by {err:.1%} (flagged {r.status}); "
        checks.append(Check(
            case, f"T* from {state}", "ompl Dubins" + ("" if exact else " (bound)"), ref,
            "casadi-mintime", T, abs(err), "<= 0.5%, or uncertain; never below", ok,
            f"{missed}status {r.status}; optima "
            f"{[round(o['T'], 2) for o in r.info['local_optima'][:4]]}; OMPL path clears the "
            f"vehicle by {clear:.1f}"))
    return checks


INTERCEPT_STATES = ((100.0, 0.0, 180.0), (150.0, 90.0, 0.0), (60.0, -45.0, 90.0))


def intercept_case(quick: bool, report: Report) -> list[Check]:
    """The paper's segment with sigma = 0: refined MCA grids against the CasADi T*."""
    case = "intercept, sigma = 0"
    if not _installed("casadi"):
        return [_skip(case, "T*", "casadi-mintime", "mca-pi", "casadi not installed")]
    grids = ((25, 20), (50, 10)) if quick else ((25, 20), (50, 10), (100, 5))
    x0s = [np.array([r, math.radians(p), math.radians(a)]) for r, p, a in INTERCEPT_STATES]
    mca = []
    finest = None
    for n, step in grids:
        p = problem_from_dict(_variant("multi_vehicle_intercept.toml", **{
            "axis.0.n": n, "axis.1.step": step, "axis.2.step": step, "parameters.sigma": 0.0}))
        res = get_solver("mca-pi").solve(p, options=_opts(1e-4))
        mca.append([float(p.grid.interpolate(res.value, x)[0]) for x in x0s])
        finest = (p, res)
    # CasADi from the constant-control guesses and from a rollout of the finest MCA policy: the
    # constant guesses alone stop in local optima (see docs/validation.md).
    p, res = finest
    u_grid = p.controls.values[res.policy, 0]

    def mca_policy(x):
        return np.array([p.grid.interpolate(u_grid, x)[0]])

    def mca_policy_nearest(x):  # a second, independent guess from the same controller
        return np.array([u_grid[p.grid.nearest_index(x.reshape(-1, 1))[0]]])

    full = problem_from_dict(_variant("multi_vehicle_intercept.toml", **{"parameters.sigma": 0.0}))
    checks = []
    sizes = [n * (360 // s) ** 2 for n, s in grids]
    report.convergence = {"states": sizes, "cases": []}
    for i, (state, x0) in enumerate(zip(INTERCEPT_STATES, x0s, strict=True)):
        r = get_solver("casadi-mintime").solve(full, x0=x0,
                                                 guess_policies=[mca_policy, mca_policy_nearest])
        T = float(r.value)
        errs = [abs(m[i] - T) / T for m in mca]
        monotone = all(b < a for a, b in itertools.pairwise(errs))
        hs = [1.0 / s for s in (360 // s for _, s in grids)]
        order = _order(hs, errs)
        report.convergence["cases"].append({"state": state, "T": T, "mca": [m[i] for m in mca],
                                            "rel_error": errs})
        # an unconfirmed T* is no reference: report the numbers, pass or fail nothing
        confirmed = r.status == "converged"
        checks.append(Check(
            case, f"from (r, phi, alpha) = {state}", "casadi-mintime" + ("" if confirmed else
                                                                        " (uncertain)"),
            T, "mca-pi", mca[-1][i], errs[-1], "relative error decreasing, order >= 0.5",
            bool(monotone and order >= 0.5) if confirmed else None,
            f"MCA {[round(m[i], 1) for m in mca]} on {sizes} states, rel. errors "
            f"{[round(e, 3) for e in errs]}, order {order:.2f}; {r.message}"))
    return checks


def run(quick: bool = False) -> Report:
    report = Report()
    report.checks += brownian_case(quick)
    report.checks += lqr_case(quick)
    report.checks += double_integrator_case(quick)
    report.checks += dubins_case(quick)
    report.checks += dubins_intercept_case(quick)
    report.checks += intercept_case(quick, report)
    return report


def plot_convergence(report: Report, path) -> None:

    conv = report.convergence
    fig, ax = new_figure(figsize=(6, 4))
    for c in conv.get("cases", []):
        ax.loglog(conv["states"], c["rel_error"], "o-",
                  label=f"(r, phi, alpha) = {c['state']}, T* = {c['T']:.1f}")
    ax.set_xlabel("grid states")
    ax.set_ylabel("|V_MCA - T*| / T*")
    ax.set_title("Intercept segment, sigma = 0: MCA vs CasADi")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    save_figure(fig, path)


def format_table(checks: list[Check]) -> str:
    """The validation table as text: case, quantity, reference, solver, value, error, tol, result."""
    def num(x):
        return "-" if x is None else f"{x:.6g}"

    head = f"{'case':27s} {'quantity':52s} {'reference':>26s} {'solver':>15s} {'value':>11s} " \
           f"{'error':>10s}  {'tolerance':32s} result"
    lines = [head, "-" * len(head)]
    for c in checks:
        result = "skipped" if c.passed is None and c.note and c.value is None else (
            "report" if c.passed is None else ("pass" if c.passed else "FAIL"))
        ref = f"{c.reference} {num(c.reference_value)}"
        lines.append(f"{c.case:27s} {c.quantity[:52]:52s} {ref[:26]:>26s} {c.solver:>15s} "
                     f"{num(c.value):>11s} {num(c.error):>10s}  {c.tol[:32]:32s} {result}")
        if c.note and (c.passed is False or "errors" in c.note or result == "skipped"):
            lines.append(f"{'':27s}   {c.note}")
    failed = sum(c.passed is False for c in checks)
    lines.append(f"{len(checks)} checks, {failed} failed")
    return "\n".join(lines)
