"""The on-the-fly chain (``[scheme] storage = "on-the-fly"``) is the stored upwind chain without its
arrays: the same transitions, the same value iteration, the same U, in a fraction of the memory.

The reference for every number here is the stored chain of the same problem, built by
:func:`occtoolbox.build_chain` and solved by the stored backends, which the rest of the suite checks
against closed forms, other solvers and the closed loop.
"""

from __future__ import annotations

import tracemalloc
from dataclasses import replace

import numba
import numpy as np
import pytest

from occtoolbox import SolveOptions, build_chain, get_solver, problem_from_dict
from occtoolbox.chains.on_the_fly import OnTheFlyChain
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.errors import ArgumentError, DynamicsError, ProblemFileError, SolverNotFoundError
from occtoolbox.problems import path as shipped
from occtoolbox.solvers.mca_pi import coarser_problem
from occtoolbox.solving.segment import solve_segment


def _pair(name: str, **axes) -> tuple:
    """The shipped problem ``name`` as a fast upwind problem, stored and on the fly, with axes
    resized by ``axes`` (``{"r": {"n": 20}}``) to keep the test short."""
    data = read_toml(shipped(name + ".toml"))
    for axis in data["axis"]:
        axis.update(axes.get(axis["name"], {}))
    data["solver"] = {k: v for k, v in data.get("solver", {}).items() if k in ("tol", "bk_tol")}
    stored = problem_from_dict({**data, "scheme": {"accuracy": "fast"}}, f"{name} stored")
    on_the_fly = problem_from_dict({**data, "scheme": {"accuracy": "fast", "storage": "on-the-fly"}},
                                   f"{name} on the fly")
    return stored, on_the_fly


#: Each problem's dynamics compile into a module of their own (10-40 s on 2 cores, once per
#: install): the default suite solves the paper intercept and checks the LQR's transitions (a
#: running cost in u, a discount); the rest runs under ``-m slow``.
SLOW = ("brownian_exit_1d", "intercept_speed_4d", "boat_current_2d")
SOLVED = ("multi_vehicle_intercept",)
PROBLEMS = {
    "brownian_exit_1d": {},
    "boat_current_2d": {"x": {"n": 41}, "y": {"n": 41}},  # 32 headings, a periodic control
    "lqr_2d": {"x": {"n": 21}, "v": {"n": 21}},  # no target, discount, cost written in u
    "multi_vehicle_intercept": {"r": {"n": 20}, "phi": {"step": 15}, "alpha": {"step": 15}},
    "intercept_speed_4d": {"r": {"n": 12}, "phi": {"step": 30}, "alpha": {"step": 30},
                           "v": {"n": 5}},
}


def _marked(names, default=None):
    """``names`` as parameters, the slow ones (all but ``default``, where given) marked."""
    slow = SLOW if default is None else [n for n in names if n not in default]
    return [pytest.param(n, marks=pytest.mark.slow) if n in slow else n for n in names]


@pytest.mark.parametrize("name", _marked(PROBLEMS))
def test_every_transition_is_the_stored_chains(name):
    """Every probability, neighbour, holding time and cost of every state and control, from the
    kernels, equals the stored chain's: computed by the same arithmetic, they agree to the last
    bit on this machine, and the test allows 1e-12 relative for a libm that rounds differently."""
    stored, on_the_fly = _pair(name, **PROBLEMS[name])
    chain, lazy = build_chain(stored), build_chain(on_the_fly)
    assert isinstance(lazy, OnTheFlyChain) and lazy.problem_hash == on_the_fly.hash
    np.testing.assert_array_equal(lazy.status, chain.status)
    assert lazy.min_running_cost == pytest.approx(chain.min_running_cost, rel=1e-12)
    prob, neighbours, dt, cost_dt = lazy.rows(np.arange(stored.grid.size))
    np.testing.assert_array_equal(neighbours, chain.neighbours)
    np.testing.assert_array_equal(np.isfinite(dt), np.isfinite(chain.dt))
    np.testing.assert_allclose(prob, chain.prob, rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(dt, chain.dt, rtol=1e-12)
    np.testing.assert_allclose(cost_dt, chain.cost_dt, rtol=1e-12)
    assert lazy.nbytes < 2 * stored.grid.size + 4096  # the status, and a few small tables


@pytest.mark.parametrize("name", _marked(["boat_current_2d", "lqr_2d", "multi_vehicle_intercept",
                                          "intercept_speed_4d"], SOLVED))
def test_value_iteration_gives_the_stored_chains_values(name):
    """``mca-vi-otf`` is ``mca-vi`` on the same chain: the same sweeps, the same stopping sweep, V
    to 1e-12 and the same policy."""
    stored, on_the_fly = _pair(name, **PROBLEMS[name])
    options = SolveOptions(tol=1e-6)
    a = get_solver("mca-vi", problem=stored).solve(stored, build_chain(stored), options=options)
    b = get_solver("mca-vi-otf", problem=on_the_fly).solve(on_the_fly, options=options)
    assert a.success and b.success and a.iterations == b.iterations
    np.testing.assert_allclose(b.value, a.value, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(b.policy, a.policy)


def test_modified_policy_iteration_reaches_value_iterations_values_in_fewer_sweeps():
    """``mca-mpi-otf`` stops by value iteration's rule, so its V and value iteration's lie within
    the sum of their bounds; the sweeps of the policy alone between Bellman sweeps cut the Bellman
    sweeps it needs."""
    _, on_the_fly = _pair("multi_vehicle_intercept", **PROBLEMS["multi_vehicle_intercept"])
    options = SolveOptions(tol=1e-6)
    vi = get_solver("mca-vi-otf").solve(on_the_fly, options=options)
    mpi = get_solver("mca-mpi-otf").solve(on_the_fly, options=options)
    assert vi.success and mpi.success and mpi.iterations < vi.iterations / 2
    assert np.max(np.abs(mpi.value - vi.value)) <= vi.error_bound + mpi.error_bound
    assert "of the policy alone" in mpi.message


@pytest.mark.parametrize("method", ["kolmogorov-otf", "kolmogorov-otf-gmres"])
@pytest.mark.parametrize("name", _marked(["boat_current_2d", "multi_vehicle_intercept",
                                          "intercept_speed_4d"], SOLVED))
def test_kolmogorov_on_the_fly_agrees_with_gmres_on_the_stored_chain(name, method):
    """U of one policy on the fly (by Gauss-Seidel, or by GMRES on the policy's rows) and by GMRES
    on the stored system: all stop at a relative residual of 1e-9, so they agree to within their
    bounds (rho max U / (1 - rho))."""
    stored, on_the_fly = _pair(name, **PROBLEMS[name])
    chain = build_chain(stored)
    policy = get_solver("mca-pi").solve(stored, chain, options=SolveOptions(tol=1e-8)).policy
    options = SolveOptions(tol=1e-9, max_iterations=200_000)
    a = get_solver("kolmogorov").solve(stored, policy, chain, options=options)
    b = get_solver(method).solve(on_the_fly, policy, options=options)
    assert a.success and b.success
    assert np.max(np.abs(b.value - a.value)) <= a.error_bound + b.error_bound
    assert np.max(np.abs(b.value - a.value)) <= 1e-6 * np.max(a.value)


@pytest.mark.parametrize("name", _marked(["multi_vehicle_intercept", "intercept_speed_4d"], SOLVED))
def test_policy_iteration_on_the_fly_gives_the_stored_policy_iterations_values(name):
    """``mca-pi-otf`` evaluates each policy on its own rows, computed from the on-the-fly chain,
    with the stored solver's multigrid GMRES and stopping rule: V within both error bounds of
    ``mca-pi``'s on the stored chain, the same policy, in as few policy updates."""
    stored, on_the_fly = _pair(name, **PROBLEMS[name])
    options = SolveOptions(tol=1e-7)
    a = get_solver("mca-pi").solve(stored, build_chain(stored), options=options)
    b = get_solver("mca-pi-otf", problem=on_the_fly).solve(on_the_fly, options=options)
    assert a.success and b.success
    assert np.max(np.abs(b.value - a.value)) <= a.error_bound + b.error_bound
    np.testing.assert_array_equal(b.policy, a.policy)
    assert b.iterations <= a.iterations + 2


def test_policy_iteration_on_the_fly_starts_without_a_coarse_level():
    """A grid that cannot be halved (4 x 6 x 6) has no cascade: ``mca-pi-otf`` starts from a rough
    ``mca-mpi-otf`` value instead (from the boundary values PI stalls with an infinite bound), and
    gives ``mca-pi``'s V and policy."""
    stored, on_the_fly = _pair("multi_vehicle_intercept", r={"n": 4}, phi={"step": 60},
                               alpha={"step": 60})
    assert coarser_problem(stored) is None
    options = SolveOptions(tol=1e-7)
    a = get_solver("mca-pi").solve(stored, build_chain(stored), options=options)
    b = get_solver("mca-pi-otf").solve(on_the_fly, options=options)
    assert a.success and b.success, b.message
    assert np.max(np.abs(b.value - a.value)) <= a.error_bound + b.error_bound
    np.testing.assert_array_equal(b.policy, a.policy)


def test_the_policy_row_solvers_refuse_a_grid_whose_rows_do_not_fit(monkeypatch):
    """``mca-pi-otf`` and ``kolmogorov-otf-gmres`` hold a policy's rows (400 bytes a state in 5-D):
    where those do not fit they refuse before any work, in one line naming the lean backends."""
    from occtoolbox import ResourceError

    _, on_the_fly = _pair("multi_vehicle_intercept", **PROBLEMS["multi_vehicle_intercept"])
    chain = build_chain(on_the_fly)
    n = chain.n_states
    monkeypatch.setenv("OCCTOOLBOX_MEMORY_LIMIT", str(100 * n))  # the chain's 64 B fit, rows not
    with pytest.raises(ResourceError, match=r"policy iteration on the fly .* use "
                                            r"method='mca-mpi-otf' and bk='kolmogorov-otf'"):
        get_solver("kolmogorov-otf-gmres").solve(on_the_fly, np.zeros(n, dtype=np.int64), chain)
    with pytest.raises(ResourceError, match="OCCTOOLBOX_MEMORY_LIMIT"):
        get_solver("mca-pi-otf").solve(on_the_fly, chain, value0=np.zeros(n))


def test_the_numbers_are_the_same_at_every_thread_count():
    """The sweeps run in one thread in a fixed order; the residual and greedy kernels write each
    state's entry from that state alone: V, the policy and U do not depend on the thread count."""
    _, on_the_fly = _pair("multi_vehicle_intercept", r={"n": 12}, phi={"step": 20},
                          alpha={"step": 20})
    before = numba.get_num_threads()
    results = []
    try:
        for threads in sorted({1, numba.config.NUMBA_NUM_THREADS}):
            numba.set_num_threads(threads)
            controller = solve_segment(on_the_fly)[0]
            results.append((controller.value_grid, controller.policy_grid, controller.time_grid))
    finally:
        numba.set_num_threads(before)
    for later in results[1:]:
        for a, b in zip(results[0], later, strict=True):
            np.testing.assert_array_equal(a, b)


def test_a_problem_file_on_the_fly_solves_to_the_stored_controller(tmp_path):
    """From the file to the controller: ``storage = "on-the-fly"`` picks its own backends, and the
    controller's V and U are the stored solve's to within the solvers' tolerances (PI and GMRES
    there, value iteration and Gauss-Seidel here)."""
    stored, on_the_fly = _pair("multi_vehicle_intercept", **PROBLEMS["multi_vehicle_intercept"])
    assert (on_the_fly.settings.hjb_method, on_the_fly.settings.bk_method) == \
        ("mca-mpi-otf", "kolmogorov-otf")
    a, hjb_a, _ = solve_segment(stored)
    b, hjb_b, bk_b = solve_segment(on_the_fly)
    assert hjb_b.success and bk_b.success
    free = ~(stored.target_mask | stored.avoid_mask)
    assert np.max(np.abs(b.value_grid - a.value_grid)[free]) <= hjb_a.error_bound + \
        hjb_b.error_bound
    assert np.max(np.abs(b.time_grid - a.time_grid)) <= 2e-5 * np.max(a.time_grid)
    path = b.save(tmp_path / "otf.npz")
    assert np.array_equal(type(b).load(path).time_grid, b.time_grid)


@pytest.mark.slow  # the LQR's dynamics compile a module of their own
def test_a_discounted_problem_without_target_solves_on_the_fly():
    stored, on_the_fly = _pair("lqr_2d", **PROBLEMS["lqr_2d"])
    a = solve_segment(stored)[0]
    b, hjb, bk = solve_segment(on_the_fly)
    assert hjb.success and bk.success and np.all(np.isposinf(b.time_grid))
    assert np.max(np.abs(b.value_grid - a.value_grid)) <= 1e-5


def test_a_solve_on_the_fly_holds_under_80_bytes_a_state():
    """The whole solve, HJB and Kolmogorov, as numpy allocates it (tracemalloc): at most 80 bytes a
    state on a 40 x 18 x 18 intercept (59.6 measured; 59.3 on 20 x 36 x 36, so the fixed part is
    small). Its stored chain alone is 217 bytes a state, and the 6-D
    point mass's 2905, where the solve on the fly peaks at 59 (docs/performance.md)."""
    _, on_the_fly = _pair("multi_vehicle_intercept", r={"n": 12}, phi={"step": 30},
                          alpha={"step": 30})
    solve_segment(on_the_fly)  # the kernels, compiled outside the trace
    _, problem = _pair("multi_vehicle_intercept", r={"n": 40}, phi={"step": 20},
                       alpha={"step": 20})
    tracemalloc.start()
    try:
        controller, hjb, bk = solve_segment(problem)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert hjb.success and bk.success and np.isfinite(controller.time_grid).all()
    assert peak / problem.grid.size <= 80


def test_a_stored_backend_is_refused_by_name_for_an_on_the_fly_problem():
    _, on_the_fly = _pair("brownian_exit_1d")  # refused before anything compiles
    with pytest.raises(SolverNotFoundError, match=r"storage 'stored'.*'on-the-fly'.*these can: "
                                                  r"mca-mpi-otf, mca-pi-otf, mca-vi-otf"):
        get_solver("mca-pi", kind="hjb", problem=on_the_fly)
    with pytest.raises(ArgumentError, match="storage"):  # called directly, without the registry
        get_solver("mca-pi").solve(on_the_fly)
    stored, _ = _pair("brownian_exit_1d")
    with pytest.raises(SolverNotFoundError, match="'on-the-fly'"):
        get_solver("mca-vi-otf", problem=stored)


@pytest.mark.parametrize(("scheme", "key", "match"), [
    ({"storage": "on-the-fly"}, "scheme.storage", r"upwind chain only; add accuracy = \"fast\""),
    ({"storage": "in-the-cloud"}, "scheme.storage", "must be one of"),
    ({"accuracy": "accurate", "storage": "on-the-fly"}, "scheme", "upwind chain only"),
    ({"accuracy": "fast", "storage": "on-the-fly", "precision": "single"}, "scheme",
     "remove precision"),
])
def test_a_storage_the_scheme_cannot_take_is_one_line_naming_the_key(scheme, key, match):
    data = read_toml(shipped("brownian_exit_1d.toml"))
    data["scheme"] = scheme
    with pytest.raises(ProblemFileError, match=match) as caught:
        problem_from_dict(data, "bad.toml")
    assert f"key '{key}'" in str(caught.value) and "\n" not in str(caught.value)


def test_dynamics_that_fail_on_the_fly_are_named_with_their_state():
    """The paper's relative dynamics divide by r: on a grid down to r = 0 they are infinite there
    (inside the avoid set, which is checked like any state, as the stored build checks it)."""
    _, on_the_fly = _pair("multi_vehicle_intercept", r={"lo": 0.0, "n": 21}, phi={"step": 10},
                          alpha={"step": 10})
    with pytest.raises(DynamicsError, match=r"drift is not finite at state r=0, .* with control "
                                            r"\{'u': -0.05\} \(axis phi\)"):
        build_chain(on_the_fly)


def test_python_callable_dynamics_cannot_go_on_the_fly():
    from occtoolbox import SDE, Axis, Box, ControlSet, Grid, Scheme, SegmentProblem

    problem = SegmentProblem(
        Grid((Axis("x", 0.0, 1.0, 11),)),
        SDE(lambda x, u, p: np.broadcast_to(u, x.shape), lambda x, u, p: np.ones_like(x)),
        ControlSet(("u",), np.array([[-1.0], [1.0]])), Box((("x", 1.0, 1.0),)),
        scheme=Scheme(storage="on-the-fly"))
    with pytest.raises(ArgumentError, match="written as expressions"):
        build_chain(problem)


def test_kolmogorov_on_the_fly_refuses_a_margin_and_a_bad_policy_in_one_line():
    _, on_the_fly = _pair("multi_vehicle_intercept", r={"n": 12}, phi={"step": 30},
                          alpha={"step": 30})
    with_margin = on_the_fly.with_(settings=replace(on_the_fly.settings, bk_margin="auto"))
    with pytest.raises(SolverNotFoundError, match="bk_margin computes U on a larger grid"):
        get_solver("kolmogorov-otf", problem=with_margin)
    solver = get_solver("kolmogorov-otf", problem=on_the_fly)
    n = on_the_fly.grid.size
    for policy, match in ((np.zeros(n - 1, dtype=int), "policy must be integers of shape"),
                          (np.zeros(n), "policy must be integers of shape"),
                          (np.full(n, 7), r"policy entries must be in \[0, 3\)")):
        with pytest.raises(ArgumentError, match=match) as caught:
            solver.solve(on_the_fly, policy)
        assert "\n" not in str(caught.value)
