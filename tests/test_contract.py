"""The backend contract (occtoolbox/solving/registry.py): one ``solve`` signature per kind, capability checks
in ``get_solver``, and every registered backend run through that signature on the shared reference
problems, with the chain built once and handed over."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from occtoolbox import (
    ArgumentError,
    MinTimeOptions,
    SolveOptions,
    SolverNotFoundError,
    available_solvers,
    build_chain,
    get_solver,
    problem_from_dict,
)
from occtoolbox.solving.registry import _REGISTRY, CONTRACTS, KINDS
from occtoolbox.solving.result import SolveResult

from reference_problems import brownian_exit, pure_drift, pure_drift_otf, reference_params, takes

ALL = available_solvers(installed_only=False)
TIGHT = SolveOptions(tol=1e-9, max_iterations=500_000)


def _signature(function) -> list[tuple]:
    return [(p.name, p.kind, p.default) for p in inspect.signature(function).parameters.values()]


@pytest.mark.parametrize("name", ALL)
def test_each_backend_has_its_kinds_signature(name):
    cls = _REGISTRY[name]
    assert cls.kind in KINDS and issubclass(cls, CONTRACTS[cls.kind])
    assert _signature(cls.solve) == _signature(CONTRACTS[cls.kind].solve), (
        f"{name}.solve{inspect.signature(cls.solve)} differs from the {cls.kind!r} contract "
        f"{inspect.signature(CONTRACTS[cls.kind].solve)}")
    assert isinstance(cls.is_installed(), bool)


def test_registering_a_backend_of_the_wrong_base_is_refused():
    from occtoolbox.solving.registry import PolicySolver, Solver, register

    class Loose(Solver):
        name, kind = "loose", "hjb"

        def solve(self, problem, **kwargs):  # pragma: no cover - never registered
            return None

    with pytest.raises(TypeError, match="must subclass HJBSolver"):
        register(Loose)

    class Unknown(PolicySolver):
        name, kind = "unknown", "sweep"

        def solve(self, problem, policy, chain=None, *, options=None, value0=None):
            return None  # pragma: no cover

    with pytest.raises(ValueError, match="unknown solver kind"):
        register(Unknown)
    assert "loose" not in _REGISTRY and "unknown" not in _REGISTRY


@pytest.mark.parametrize("ref", reference_params())
def test_every_mca_backend_through_the_contract(ref):
    """hjb backends give V, policy backends U, from one chain built once; both against the closed
    form within the reference's tolerance, and each result is a SolveResult that says converged.
    Every backend that works on the reference's chain storage takes part."""
    problem = ref.problem
    chain = build_chain(problem)
    exact = ref.exact(problem.coordinates)
    policies = []
    for name in filter(lambda n: takes(n, problem), available_solvers("hjb")):
        solver = get_solver(name, kind="hjb", problem=problem)
        result = solver.solve(problem, chain, options=TIGHT)
        assert isinstance(result, SolveResult) and result.success, (name, result.message)
        assert result.method == name and result.value.shape == (problem.grid.size,)
        assert np.abs(result.value - exact).max() <= ref.tol, name
        policies.append(result.policy)
    for name in filter(lambda n: takes(n, problem), available_solvers("policy")):
        if not get_solver(name, kind="policy").can_solve(problem)[0]:
            continue  # kolmogorov-richardson needs expression dynamics (tested in test_linear.py)
        solver = get_solver(name, kind="policy", problem=problem)
        for policy in policies:
            result = solver.solve(problem, policy, chain, options=SolveOptions(tol=1e-11))
            assert isinstance(result, SolveResult) and result.success, (name, result.message)
            assert np.abs(result.value - exact).max() <= ref.tol, name


@pytest.mark.parametrize("problem_of", [pure_drift, pytest.param(pure_drift_otf,
                                                                   marks=pytest.mark.slow)])
def test_a_chain_of_another_problem_is_refused(problem_of):
    chain, other = build_chain(problem_of(21)), problem_of(41)
    for name in filter(lambda n: takes(n, other), available_solvers("hjb")):
        with pytest.raises(ArgumentError, match="built for another problem"):
            get_solver(name).solve(other, chain)
    if problem_of is pure_drift_otf:
        with pytest.raises(ArgumentError, match="on-the-fly chain"):
            get_solver("mca-vi-otf").solve(pure_drift_otf(21), build_chain(pure_drift(21)))
        return
    chain = build_chain(brownian_exit(21))
    with pytest.raises(ArgumentError, match="built for another problem"):
        get_solver("kolmogorov").solve(brownian_exit(41), np.zeros(41, dtype=int), chain)
    with pytest.raises(ArgumentError, match="must be a MarkovChain"):
        get_solver("mca-vi").solve(brownian_exit(21), chain.prob)


DRIFT_1D = {
    "name": "drift_1d",
    "axis": [{"name": "x", "lo": 0.0, "hi": 3.0, "n": 31}],
    "control": [{"name": "u", "lo": 0.4, "hi": 0.8, "n": 2}],
    "drift": {"x": "u"},
    "diffusion": {"x": "0"},
    "target": {"x": [3.0, 3.0]},
}


@pytest.mark.parametrize("name", available_solvers("mintime"))
def test_every_mintime_backend_through_the_contract(name):
    """dx = u dt, u in [0.4, 0.8], target x = 3: T* = (3 - x0) / 0.8."""
    problem = problem_from_dict(DRIFT_1D)
    solver = get_solver(name, kind="mintime", problem=problem)
    result = solver.solve(problem, np.array([0.6]), options=MinTimeOptions(intervals=20))
    assert isinstance(result, SolveResult) and result.success, result.message
    assert abs(float(result.value) - 2.4 / 0.8) <= 1e-5


def test_get_solver_says_why_a_backend_cannot_serve():
    big = brownian_exit(100_001)  # 100,001 x 3 LP rows: over the LP's limit
    if _REGISTRY["mca-lp"].is_installed():
        with pytest.raises(SolverNotFoundError, match=r"cannot solve 'brownian'.*constraints.*"
                           r"these can: mca-pi, mca-vi"):
            get_solver("mca-lp", problem=big)
    if _REGISTRY["casadi-mintime"].is_installed():
        with pytest.raises(SolverNotFoundError, match="needs dynamics written as expressions"):
            get_solver("casadi-mintime", problem=brownian_exit(11))
    assert get_solver("mca-pi", problem=big).name == "mca-pi"


@pytest.mark.parametrize("name", ["mca-vi", "mca-pi", "kolmogorov"])
def test_callback_sees_every_iteration(name):
    """SolveOptions(callback=...) is called once per iteration with (iteration, residual, bound)."""
    problem = brownian_exit(41)
    chain = build_chain(problem)
    calls = []
    options = SolveOptions(tol=1e-8, max_iterations=100_000, check_every=25,
                           callback=lambda *args: calls.append(args))
    if name == "kolmogorov":
        policy = get_solver("mca-pi").solve(problem, chain, options=TIGHT).policy
        result = get_solver(name).solve(problem, policy, chain, options=options)
        assert all(bound is None for _, _, bound in calls)
    else:  # from V = 0: policy iteration's cascade could start it at the answer (no iterations)
        result = get_solver(name).solve(problem, chain, options=options,
                                        value0=np.zeros(problem.grid.size))
        assert calls[-1][2] == pytest.approx(result.error_bound) and calls[-1][2] <= 1e-8
    assert result.success and calls
    iterations = [it for it, _, _ in calls]
    assert iterations == sorted(iterations) and iterations[-1] == result.iterations
    assert all(isinstance(r, float) and r >= 0 for _, r, _ in calls)


def test_an_exception_in_the_callback_stops_the_solve():
    def stop(iteration, residual, bound):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        get_solver("mca-vi").solve(brownian_exit(41), options=SolveOptions(callback=stop))
    with pytest.raises(ArgumentError, match="callback must be callable"):
        SolveOptions(callback="print")
