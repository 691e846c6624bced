"""Every HJB solver and the Kolmogorov solver against closed forms and each other."""

from __future__ import annotations

import numpy as np
import pytest

from occtoolbox import (
    ConvergenceError,
    ConvergenceWarning,
    SolveOptions,
    SolverNotFoundError,
    available_solvers,
    build_chain,
    get_solver,
    load_problem,
)
from occtoolbox.definition.scheme import Scheme

from reference_problems import (
    REFERENCES,
    Axis,
    brownian_exact,
    brownian_exit,
    brownian_exit_otf,
    reference_params,
    takes,
)

HJB = available_solvers("hjb")
TIGHT = SolveOptions(tol=1e-9, max_iterations=500_000)


def test_registry_lists_builtin_solvers():
    assert {"mca-vi", "mca-pi"} <= set(HJB)
    assert "kolmogorov" in available_solvers("policy")
    with pytest.raises(SolverNotFoundError, match="no solver named 'nope'"):
        get_solver("nope")
    with pytest.raises(SolverNotFoundError, match="is a 'policy' solver"):
        get_solver("kolmogorov", kind="hjb")


@pytest.mark.parametrize("method", HJB)
@pytest.mark.parametrize("ref", reference_params())
def test_reference_problems(method, ref):
    if not takes(method, ref.problem):
        pytest.skip(f"{method} works on another chain storage than {ref.name}'s")
    solver = get_solver(method)
    res = solver.solve(ref.problem, options=TIGHT)
    assert res.success, res.message
    exact = ref.exact(ref.problem.coordinates)
    assert np.abs(res.value - exact).max() <= ref.tol
    otf = ref.problem.scheme.on_the_fly
    U = get_solver("kolmogorov-otf" if otf else "kolmogorov").solve(
        ref.problem, policy=res.policy, options=SolveOptions(tol=1e-11, max_iterations=10**6))
    assert U.success
    assert np.abs(U.value - exact).max() <= ref.tol
    # the bound the solver reports really bounds its distance to the exact discrete solution
    ref_sol = get_solver("mca-vi-otf" if otf else "mca-vi").solve(
        ref.problem, options=SolveOptions(tol=1e-12, max_iterations=10**6))
    assert np.abs(res.value - ref_sol.value).max() <= res.error_bound + 1e-12


def test_pure_drift_is_exact():
    ref = REFERENCES[1]
    res = get_solver("mca-vi").solve(ref.problem, options=TIGHT)
    np.testing.assert_allclose(res.value, ref.exact(ref.problem.coordinates), atol=1e-9, rtol=0)
    free = build_chain(ref.problem).status == 0
    assert (ref.problem.controls.values[res.policy[free], 0] == 0.8).all()


@pytest.mark.parametrize("scheme", ["upwind", "semi-lagrangian"])
# Gauss-Seidel VI, the reference, takes 20-25 s per scheme here: -m slow, so that the default suite
# keeps to 10 minutes; policy iteration and the LP fit the same slope in the default suite
@pytest.mark.parametrize("method", [pytest.param(m, marks=pytest.mark.slow)
                                    if m == "mca-vi" or m.endswith("-otf") else m for m in HJB])
def test_first_order_convergence(method, scheme):
    """Error at grid points shrinks like h: fitted slope of log(err) vs log(h) is about 1 for both
    schemes (semi-Lagrangian: max errors 0.066, 0.034, 0.019, 0.010, slope 0.9)."""
    if method == "mca-lp" and scheme != "upwind":
        pytest.skip("the LP is checked on the semi-Lagrangian chain by the reference problems")
    if method.endswith("-otf") and scheme != "upwind":
        pytest.skip("the on-the-fly chain is the upwind one")
    hs, errs = [], []
    for n in (21, 41, 81, 161):
        problem = brownian_exit_otf(n) if method.endswith("-otf") else \
            brownian_exit(n).with_(scheme=Scheme(scheme))
        res = get_solver(method).solve(problem, options=TIGHT)
        x = problem.coordinates[0]
        hs.append(problem.grid.steps[0])
        errs.append(np.abs(res.value - brownian_exact(x)).max())
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert (0.85 if scheme == "upwind" else 0.75) <= slope <= 1.15, (slope, errs)
    assert errs[-1] < errs[0] / 6


def test_decoupled_periodic_axis_leaves_result_unchanged():
    base = brownian_exit(41)
    extra = Axis("theta", -np.pi, np.pi, 12, periodic=True)
    big = brownian_exit(41, extra_axis=extra)
    v1 = get_solver("mca-pi").solve(base, options=TIGHT).value
    v2 = get_solver("mca-pi").solve(big, options=TIGHT).value.reshape(41, 12)
    assert np.abs(v2 - v1[:, None]).max() < 1e-7


@pytest.mark.parametrize("name", ["double_integrator_2d.toml", "brownian_exit_1d.toml"])
def test_value_and_policy_iteration_agree(problems_dir, name):
    problem = load_problem(problems_dir / name)
    vi = get_solver("mca-vi").solve(problem, options=SolveOptions(tol=1e-7, max_iterations=10**6))
    pi = get_solver("mca-pi").solve(problem, options=SolveOptions(tol=1e-7))
    assert vi.success and pi.success
    assert np.abs(vi.value - pi.value).max() <= vi.error_bound + pi.error_bound
    # policies agree except where two controls tie to within the solve tolerance
    free = build_chain(problem).status == 0
    differ = free & (vi.policy != pi.policy)
    assert differ.sum() <= 0.01 * free.sum()


def test_value_and_policy_iteration_agree_on_intercept(small_intercept):
    vi = get_solver("mca-vi").solve(small_intercept, options=SolveOptions(tol=1e-4, max_iterations=10**6))
    pi = get_solver("mca-pi").solve(small_intercept, options=SolveOptions(tol=1e-4))
    assert vi.success and pi.success
    assert np.abs(vi.value - pi.value).max() <= vi.error_bound + pi.error_bound


def simulate_chain(chain, policy, start, runs, rng, max_steps=200_000):
    """Monte Carlo of the chain under a fixed policy: time to reach the target from `start`."""
    state = np.full(runs, start)
    time = np.zeros(runs)
    alive = chain.status[state] != 1
    cum = np.cumsum(chain.prob, axis=2)
    for _ in range(max_steps):
        if not alive.any():
            break
        s = state[alive]
        k = policy[s]
        time[alive] += chain.dt[s, k]
        draw = rng.random(s.size)
        j = (cum[s, k] < draw[:, None]).sum(axis=1)
        state[alive] = chain.neighbours[s, np.minimum(j, chain.neighbours.shape[1] - 1)]
        alive = chain.status[state] != 1
    assert not alive.any()
    return time


@pytest.mark.parametrize("case", ["brownian", "intercept"])
def test_kolmogorov_agrees_with_monte_carlo(case, small_intercept_controller):
    rng = np.random.default_rng(7)
    if case == "brownian":
        problem = brownian_exit(41)
        res = get_solver("mca-pi").solve(problem, options=TIGHT)
        U = get_solver("kolmogorov").solve(problem, policy=res.policy).value
        policy, starts = res.policy, [0, 20]
    else:
        ctrl = small_intercept_controller
        problem, U, policy = ctrl.problem, ctrl.time_grid, ctrl.policy_grid
        starts = [int(np.argmax(U)), int(np.argmax(problem.avoid_mask))]
    chain = build_chain(problem)
    for s in starts:
        t = simulate_chain(chain, policy, s, 4000, rng)
        half = 2.576 * t.std(ddof=1) / np.sqrt(t.size)  # 99% CI
        assert abs(t.mean() - U[s]) <= half, (s, t.mean(), U[s], half)


def test_nonconvergence_warns_or_raises():
    problem = brownian_exit(41)
    with pytest.warns(ConvergenceWarning, match="error bound") as caught:
        res = get_solver("mca-vi").solve(problem, options=SolveOptions(tol=1e-12, max_iterations=10,
                                                                       check_every=5))
    assert caught[0].filename == __file__  # the caller's line, not the library's
    assert res.status == "max_iterations" and not res.success
    assert "max_iterations" in res.message
    with pytest.raises(ConvergenceError):
        get_solver("mca-vi").solve(problem, options=SolveOptions(tol=1e-12, max_iterations=10,
                                                                 check_every=5, on_failure="raise"))


def test_result_repr_is_readable():
    res = get_solver("mca-pi").solve(brownian_exit(21), options=TIGHT)
    text = repr(res)
    for word in ("method: mca-pi", "status: converged", "iterations", "residual", "seconds"):
        assert word in text


def test_paper_generator_option_doubles_diffusion():
    p = brownian_exit(41)
    q = p.with_(generator="paper")
    # sigma^2 d2 with sigma = 1 is 1/2 (sqrt(2))^2 d2: the Ito problem with sigma = sqrt(2)
    r = brownian_exit(41, sigma=np.sqrt(2.0))
    vq = get_solver("mca-pi").solve(q, options=TIGHT).value
    vr = get_solver("mca-pi").solve(r, options=TIGHT).value
    np.testing.assert_allclose(vq, vr, atol=1e-8)


def test_fast_solver_matches_reference_on_medium_grid():
    """mca-pi against the Gauss-Seidel reference on 50 x 36 x 36 (64,800 states): the speed issue's
    tolerances, max |dV| <= 1e-3 and max |dU| / max U <= 1e-4.

    U depends on the policy, and near-tied controls (value gaps of 1e-4 exist here) may trade time
    against avoid risk, so both solvers are asked for 1e-6, which leaves no gap ambiguous."""
    from occtoolbox import problem_from_dict
    from occtoolbox.definition.problem_file import read_toml
    from occtoolbox.problems import path

    data = read_toml(path("multi_vehicle_intercept.toml"))
    data["axis"][0]["n"] = 50
    data["axis"][1]["step"] = 10
    data["axis"][2]["step"] = 10
    assert_fast_matches_reference(problem_from_dict(data), tol=1e-6)


def assert_fast_matches_reference(problem, tol):
    """mca-pi vs the Gauss-Seidel reference: max |dV| <= 1e-3 and max |dU| / max U <= 1e-4."""
    vi = get_solver("mca-vi").solve(problem, options=SolveOptions(tol=tol, max_iterations=10**6))
    pi = get_solver("mca-pi").solve(problem, options=SolveOptions(tol=tol))
    assert vi.success and pi.success
    assert np.abs(vi.value - pi.value).max() <= 1e-3
    bk = get_solver("kolmogorov")
    u_vi = bk.solve(problem, policy=vi.policy, options=SolveOptions(tol=1e-8)).value
    u_pi = bk.solve(problem, policy=pi.policy, options=SolveOptions(tol=1e-8)).value
    assert np.abs(u_vi - u_pi).max() / u_vi.max() <= 1e-4
    # the fast Kolmogorov solve at the file's tolerance against the tight one, and its own bound
    fast = bk.solve(problem, policy=pi.policy, options=SolveOptions(tol=problem.settings.bk_tol))
    assert fast.success
    assert np.abs(fast.value - u_pi).max() <= fast.error_bound + 1e-8 * u_pi.max()
    assert np.abs(fast.value - u_pi).max() / u_pi.max() <= 1e-4


@pytest.mark.slow
def test_fast_solver_matches_reference_on_paper_grid(problems_dir):
    """The paper grid (518,400 states): mca-pi against the Gauss-Seidel reference, same tolerances."""
    problem = load_problem(problems_dir / "multi_vehicle_intercept.toml")
    assert_fast_matches_reference(problem, tol=problem.settings.tol)


def test_bad_solver_arguments_are_refused():
    from occtoolbox import ArgumentError

    problem = brownian_exit(11)
    bk = get_solver("kolmogorov")
    with pytest.raises(ArgumentError, match="needs the policy"):
        bk.solve(problem, None)
    with pytest.raises(ArgumentError, match=r"shape \(11,\)"):
        bk.solve(problem, policy=np.zeros(5, dtype=int))
    with pytest.raises(ArgumentError, match=r"in \[0, 3\)"):
        bk.solve(problem, policy=np.full(11, 7))
    for bad in ({"tol": -1}, {"max_iterations": 0}, {"on_failure": "shout"}, {"rel_tol": 1.5}):
        with pytest.raises(ArgumentError):
            SolveOptions(**bad)


def test_relative_tolerance_stops_at_a_fraction_of_max_value():
    """rel_tol (used by the coarse-to-fine start) stops at max(tol, rel_tol * max V), and the bound
    still holds against a tight solve."""
    problem = brownian_exit(41)
    tight = get_solver("mca-vi").solve(problem, options=TIGHT)
    loose = SolveOptions(tol=1e-12, rel_tol=1e-2, max_iterations=10**6)
    for method in ("mca-vi", "mca-pi"):
        result = get_solver(method).solve(problem, options=loose)
        assert result.success
        assert result.error_bound <= 1e-2 * np.abs(result.value).max()
        assert np.abs(result.value - tight.value).max() <= result.error_bound + tight.error_bound
        if method == "mca-vi":  # stopped on the relative limit, far above tol
            assert result.error_bound > 1e3 * loose.tol


def test_policy_iteration_stops_where_policies_never_reach_the_target():
    """The intercept of a still vehicle without noise has policies that circle forever. Policy
    iteration used to cycle on them with an infinite bound, silently, for hours. It now stops with a
    message naming mca-vi, and value iteration solves the same problem (its bound is the check)."""
    from occtoolbox import problem_from_dict
    from occtoolbox.definition.problem_file import read_toml
    from occtoolbox.problems import path

    data = read_toml(path("multi_vehicle_intercept.toml"))
    data["parameters"].update(v_G=0.0, sigma=0.0)
    data["axis"][0]["n"] = 50
    data["axis"][1]["step"] = data["axis"][2]["step"] = 10
    problem = problem_from_dict(data)
    pi = get_solver("mca-pi").solve(problem, options=SolveOptions(tol=1e-6, on_failure="ignore"))
    vi = get_solver("mca-vi").solve(problem, options=SolveOptions(tol=1e-6, max_iterations=10**6))
    assert vi.success
    if not pi.success:  # it may also converge; what it must not do is run on without an end
        assert "stalled" in pi.message and "mca-vi" in pi.message
    else:
        assert np.abs(pi.value - vi.value).max() <= 1e-4


def test_a_target_between_the_coarse_nodes_keeps_policy_iterations_cascade():
    """A small target around a node of the grid that is not a node of the coarsened grid (a point
    target, in effect) is widened by half a coarse step a side on the cascade's coarse level, so
    policy iteration still starts from it (a 181 x 181 x 96 Dubins point ran for over 20 minutes
    without); V is the fine problem's, as policy iteration from no cascade finds it."""
    from occtoolbox.definition.problem_file import problem_from_dict, read_toml
    from occtoolbox.problems import path
    from occtoolbox.solvers.mca_pi import coarser_problem

    data = read_toml(path("double_integrator_2d.toml"))
    for axis in data["axis"]:
        axis["n"] = 121  # step 1/60; the coarsened grid's is 1/30
    data["target"] = {"x": [1 / 60 - 1 / 300, 1 / 60 + 1 / 300], "v": [1 / 60 - 1 / 300, 1 / 60 + 1 / 300]}
    problem = problem_from_dict(data)
    assert problem.target_mask.sum() == 1
    coarse = coarser_problem(problem)
    assert coarse is not None and coarse.grid.shape == (61, 61) and coarse.target_mask.any()
    options = SolveOptions(tol=1e-6)
    chain = build_chain(problem)
    cascaded = get_solver("mca-pi").solve(problem, chain, options=options)
    alone = get_solver("mca-pi").solve(problem, chain, options=options,
                                       value0=np.zeros(problem.grid.size))
    assert cascaded.success and alone.success
    np.testing.assert_allclose(cascaded.value, alone.value, rtol=0,
                               atol=cascaded.error_bound + alone.error_bound)
