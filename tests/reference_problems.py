"""Reference problems with closed-form expected values, shared by the solver tests."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from occtoolbox import SDE, Axis, Box, ControlSet, Costs, Grid, SegmentProblem, SolverSettings
from occtoolbox.definition.scheme import Scheme


@dataclass(frozen=True)
class Reference:
    name: str
    problem: SegmentProblem
    exact: Callable[[np.ndarray], np.ndarray]  # U (= V here) at grid coordinates
    tol: float  # max abs difference expected between the chain solution and `exact`


def brownian_exit(n: int = 41, mu: float = 0.5, u_max: float = 0.5, sigma: float = 1.0,
                  length: float = 2.0, extra_axis: Axis | None = None) -> SegmentProblem:
    """dx = (mu + u) dt + sigma dw, reflecting at 0, target x = L; optimal u = u_max."""
    axes = (Axis("x", 0.0, length, n),) + ((extra_axis,) if extra_axis else ())

    def drift(x, u, p):
        out = np.zeros_like(x)
        out[0] = p["mu"] + u[0]
        if extra_axis is not None:
            out[1] = 0.7  # decoupled periodic axis: its own drift and noise, no effect on x
        return out

    def diffusion(x, u, p):
        out = np.zeros_like(x)
        out[0] = p["sigma"]
        if extra_axis is not None:
            out[1] = 0.3
        return out

    return SegmentProblem(
        Grid(axes), SDE(drift, diffusion, {"mu": mu, "sigma": sigma}),
        ControlSet.from_bounds({"u": (-u_max, u_max, 3)}),
        Box.of(x=(length, length)), costs=Costs(1.0, 0.0), name="brownian",
    )


def brownian_exit_nd(ndim: int, n: int, mu: float = 0.5, u_max: float = 0.5, sigma: float = 1.0,
                     length: float = 2.0) -> SegmentProblem:
    """:func:`brownian_exit` on ``x0`` with ``ndim - 1`` more axes, each a reflected Brownian motion
    of the same sigma on [0, L] that the target (x0 = L) ignores: U depends on x0 alone, so the 1-D
    closed form holds on every grid of any dimension."""
    axes = tuple(Axis(f"x{d}", 0.0, length, n) for d in range(ndim))

    def drift(x, u, p):
        out = np.zeros_like(x)
        out[0] = p["mu"] + u[0]
        return out

    def diffusion(x, u, p):
        return np.full_like(x, p["sigma"])

    return SegmentProblem(
        Grid(axes), SDE(drift, diffusion, {"mu": mu, "sigma": sigma}),
        ControlSet.from_bounds({"u": (-u_max, u_max, 3)}),
        Box.of(x0=(length, length)), costs=Costs(1.0, 0.0), name=f"brownian-{ndim}d",
    )


def brownian_exact(x, mu=0.5, u_max=0.5, sigma=1.0, length=2.0):
    m = mu + u_max
    k = 2 * m / sigma**2
    return (length - x) / m - (np.exp(-k * x) - np.exp(-k * length)) / (m * k)


def boat_current_time(x, current=(0.5, 0.0), half: float = 0.5, points: int = 4001) -> np.ndarray:
    """Exact minimum time of a unit-speed boat with free heading, in a uniform current, from the
    states ``x`` (shape ``(2, n)``) to the box ``[-half, half]^2`` (0 inside it).

    Heading for the point p from x takes the t with ``|p - x - c t| = t``, the positive root of
    ``(1 - |c|^2) t^2 + 2 (d.c) t - |d|^2 = 0`` with ``d = p - x``; the box is first reached on its
    boundary, sampled here at ``points`` per side (a relative error below 1e-6 at these ranges).
    """
    c = np.asarray(current, dtype=float)
    s = np.linspace(-half, half, points)
    edge = np.full_like(s, half)
    boundary = np.concatenate([np.stack([s, -edge]), np.stack([s, edge]),
                               np.stack([-edge, s]), np.stack([edge, s])], axis=1)
    a = 1.0 - c @ c
    out = np.empty(x.shape[1])
    for i in range(x.shape[1]):
        d = boundary - x[:, i:i + 1]
        dc = c @ d
        out[i] = 0.0 if np.all(np.abs(x[:, i]) <= half) else \
            float(np.min((-dc + np.sqrt(dc * dc + a * np.sum(d * d, axis=0))) / a))
    return out


def states_outside_box(half_width: float, box: float, count: int, seed: int) -> np.ndarray:
    """``count`` seeded states uniform in ``[-half_width, half_width]^2`` outside the box
    ``[-box, box]^2`` (the targets of the boat and the double integrator), shape ``(2, count)``."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(-half_width, half_width, (2, 4 * count))
    return x[:, ~np.all(np.abs(x) <= box, axis=0)][:, :count]


def double_integrator_time(x, half: float = 0.05, points: int = 2001) -> np.ndarray:
    """Exact minimum time of ``x'' = u``, ``|u| <= 1``, from the states ``x`` (rows position and
    velocity, shape ``(2, n)``) to the box ``[-half, half]^2`` (0 inside it).

    Between two states the optimal control is bang-bang with at most one switch. Up then down
    (u = +1, then -1): ``x - v^2/2`` is constant on the first arc and ``x + v^2/2`` on the second,
    so the peak velocity solves ``v_m^2 = x_1 - x_0 + (v_0^2 + v_1^2)/2`` with ``v_m >= v_0, v_1``,
    and the time is ``2 v_m - v_0 - v_1``; down then up is its mirror image. The box is first
    reached on its boundary, sampled at ``points`` per side.
    """
    s = np.linspace(-half, half, points)
    edge = np.full_like(s, half)
    px = np.concatenate([s, s, -edge, edge])[None]
    pv = np.concatenate([-edge, edge, s, s])[None]
    x0, v0 = x[0][:, None], x[1][:, None]
    best = np.full((x.shape[1], px.shape[1]), np.inf)
    for sign in (1.0, -1.0):  # the peak (sign +1) or the trough (-1) of the velocity
        square = sign * (px - x0) + 0.5 * (v0**2 + pv**2)
        peak = sign * np.sqrt(np.maximum(square, 0.0))
        feasible = (square >= 0) & (sign * (peak - v0) >= -1e-12) & (sign * (peak - pv) >= -1e-12)
        best = np.minimum(best, np.where(feasible, sign * (2 * peak - v0 - pv), np.inf))
    inside = np.all(np.abs(x) <= half, axis=0)
    return np.where(inside, 0.0, best.min(axis=1))


def pure_drift(n: int = 51, speed: float = 0.8, length: float = 3.0) -> SegmentProblem:
    """dx = u dt, u in {0.4, 0.8}; the minimum time (L - x)/0.8 is exact on the chain."""
    return SegmentProblem(
        Grid((Axis("x", 0.0, length, n),)),
        SDE(lambda x, u, p: np.full_like(x, u[0]), lambda x, u, p: np.zeros_like(x)),
        ControlSet.from_bounds({"u": (speed / 2, speed, 2)}),
        Box.of(x=(length, length)), costs=Costs(1.0, 0.0), name="drift",
    )


SEMI_LAGRANGIAN = Scheme("semi-lagrangian")
ON_THE_FLY = Scheme(storage="on-the-fly")


def on_the_fly(problem: SegmentProblem, drift: str, diffusion: str) -> SegmentProblem:
    """A 1-D reference with its dynamics written as expressions (``drift``, ``diffusion`` in x, u and
    the problem's parameters) and the on-the-fly chain, which compiles them."""
    from occtoolbox.definition.expressions import parse

    names = ("x", "u", *problem.sde.params)
    sde = SDE.from_expressions(("x",), ("u",), (parse(drift, names),), (parse(diffusion, names),),
                               problem.sde.params)
    return problem.with_(sde=sde, scheme=ON_THE_FLY, name=problem.name + "-otf",
                         settings=SolverSettings(hjb_method="mca-vi-otf", bk_method="kolmogorov-otf"))


def brownian_exit_otf(n: int = 41) -> SegmentProblem:
    return on_the_fly(brownian_exit(n), "mu + u", "sigma")

REFERENCES = [
    Reference("brownian-1d", brownian_exit(81), lambda c: brownian_exact(c[0]), 0.01),
    Reference("pure-drift", pure_drift(), lambda c: (3.0 - c[0]) / 0.8, 1e-9),
    # measured errors 0.019 and 0.0375 (a path is charged up to one midpoint substep past the target)
    Reference("brownian-1d-sl", brownian_exit(81).with_(scheme=SEMI_LAGRANGIAN),
              lambda c: brownian_exact(c[0]), 0.025),
    Reference("pure-drift-sl", pure_drift().with_(scheme=SEMI_LAGRANGIAN),
              lambda c: (3.0 - c[0]) / 0.8, 0.05),
    # the upwind chain without its arrays: the same tolerances as the stored chain's
    Reference("brownian-1d-otf", brownian_exit_otf(81), lambda c: brownian_exact(c[0]), 0.01),
    Reference("pure-drift-otf", on_the_fly(pure_drift(), "u", "0"), lambda c: (3.0 - c[0]) / 0.8,
              1e-9),
]


#: References whose dynamics compile a module of their own on the fly (30-50 s on 2 cores each, which
#: the default suite's 10 minutes cannot hold): run under ``-m slow``. By default the on-the-fly
#: backends are checked against the stored chain on the paper intercept (tests/test_on_the_fly.py).
SLOW_REFERENCES = ("brownian-1d-otf", "pure-drift-otf")


def reference_params() -> list:
    """``REFERENCES`` as pytest parameters, named, the slow ones marked."""
    import pytest

    return [pytest.param(r, id=r.name, marks=pytest.mark.slow) if r.name in SLOW_REFERENCES
            else pytest.param(r, id=r.name) for r in REFERENCES]


def pure_drift_otf(n: int = 51) -> SegmentProblem:
    return on_the_fly(pure_drift(n), "u", "0")


def takes(name: str, problem: SegmentProblem) -> bool:
    """Whether the backend ``name`` works on ``problem``'s chain storage (the registry's check)."""
    from occtoolbox.solving.registry import _REGISTRY

    storages = _REGISTRY[name].storages
    return storages is None or problem.scheme.storage in storages


#: A study of the coarse intercept: 2 x 2 cells, a drawn scenario with one vehicle inside R_max
#: (tests/test_study.py runs it; tests/test_fuzz.py mutates it).
TINY_STUDY = """
name = "tiny"
base = "scenario.toml"
draws = 3
runs = 150
seed = 11

[axes]
p = [0.05, 0.2]
"parameters.v_G" = [0.4, 0.5]

[scenario]
vehicles = 3
r = { uniform = [205.0, 400.0] }
bearing_deg = { uniform = [-180.0, 180.0] }
heading_deg = { uniform = [-180.0, 180.0] }
conditions = ["one_inside_rmax", "first_outside_rmax"]

[[scenario.vehicle]]
r = { uniform = [30.0, 204.0] }
"""


def coarse_intercept_text() -> str:
    """The shipped paper problem file's text on a 20 x 24 x 24 grid, target widened to keep nodes."""
    from occtoolbox.problems import path

    text = path("multi_vehicle_intercept.toml").read_text()
    text = text.replace("n = 100", "n = 20").replace("step = 5", "step = 15")
    return text.replace("phi = [-10, 10]", "phi = [-15, 15]").replace("alpha = [-20, 20]",
                                                                       "alpha = [-30, 30]")


def coarse_intercept(n_r: int, name: str, step: float = 15, **parameters) -> SegmentProblem:
    """The paper's segment on a coarse grid (``n_r`` ranges, ``step`` degrees in both angles), with
    the target widened to two angle steps so that it still holds grid points. Keyword arguments
    replace entries of ``[parameters]`` (``v_G``, ``sigma``, ...)."""
    from occtoolbox import problem_from_dict
    from occtoolbox.definition.problem_file import read_toml
    from occtoolbox.problems import path

    data = read_toml(path("multi_vehicle_intercept.toml"))
    data["axis"][0]["n"] = n_r
    data["axis"][1]["step"] = step
    data["axis"][2]["step"] = step
    data["target"]["phi"] = [-step, step]
    data["target"]["alpha"] = [-2 * step, 2 * step]
    data["parameters"].update(parameters)
    return problem_from_dict(data, name)


def coarse_speed_intercept(n_r: int = 12, step: float = 30, n_v: int = 3,
                           precision: str | None = None) -> SegmentProblem:
    """The shipped 4-D speed intercept (problems/intercept_speed_4d.toml) on a coarse grid: ``n_r``
    ranges, ``step`` degrees in both angles, ``n_v`` speeds in [0.6, 1.4], target widened to keep
    grid points as in :func:`coarse_intercept`; ``precision`` replaces the file's."""
    from occtoolbox import problem_from_dict
    from occtoolbox.definition.problem_file import read_toml
    from occtoolbox.problems import path

    data = read_toml(path("intercept_speed_4d.toml"))
    data["axis"][0]["n"] = n_r
    data["axis"][1]["step"] = step
    data["axis"][2]["step"] = step
    data["axis"][3]["n"] = n_v
    data["target"]["phi"] = [-step, step]
    data["target"]["alpha"] = [-2 * step, 2 * step]
    if precision is not None:
        data["scheme"]["precision"] = precision
    return problem_from_dict(data, f"coarse speed intercept {n_r}x{step}x{n_v}")


def coarse_correlated_intercept(n_r: int = 9, step: float = 30, n_v: int = 3, n_omega: int = 3,
                                storage: str = "stored") -> SegmentProblem:
    """The shipped 5-D intercept with correlated steering (problems/intercept_correlated_5d.toml)
    on a coarse grid, target widened as in :func:`coarse_speed_intercept`; ``storage`` replaces
    the file's on-the-fly storage (stored: no module to compile)."""
    from occtoolbox import problem_from_dict
    from occtoolbox.definition.problem_file import read_toml
    from occtoolbox.problems import path

    data = read_toml(path("intercept_correlated_5d.toml"))
    for axis, n in zip(data["axis"], (n_r, None, None, n_v, n_omega), strict=True):
        if n is None:
            axis["step"] = step
        else:
            axis["n"] = n
    data["target"]["phi"] = [-step, step]
    data["target"]["alpha"] = [-2 * step, 2 * step]
    data["scheme"]["storage"] = storage
    data["solver"] = {"tol": 1e-6, "bk_tol": 1e-6} if storage == "stored" else data["solver"]
    return problem_from_dict(data, f"coarse correlated intercept {n_r}x{step}x{n_v}x{n_omega}")
