"""The 5-D intercept with correlated steering (problems/intercept_correlated_5d.toml): its file, its
solve on the fly, and the simulator's turn-rate state.

References: Gauss-Seidel value iteration on the stored chain of the same problem (for
``mca-pi-otf``); the controller's own numpy lookups (for the compiled observation); the stepwise
Python loop (for the compiled simulation); and the closed form of an Ornstein-Uhlenbeck turn rate's
heading variance, against a Monte Carlo with its confidence interval (for the steering).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from occtoolbox import SolveOptions, build_chain, get_solver, load_problem, solve_segment
from occtoolbox.problems import path

from reference_problems import coarse_correlated_intercept
from test_intercept import StepwiseSupervisor, assert_same_simulation


def test_shipped_file_has_15_million_states_and_the_papers_long_run_heading_noise():
    """>= 15 M states; omega an OU state with sigma_omega tau = sigma, its axis +-3 stationary
    standard deviations; the solver pair that fits the memory."""
    problem = load_problem(path("intercept_correlated_5d.toml"))
    assert problem.grid.names == ("r", "phi", "alpha", "v", "omega")
    assert problem.grid.size >= 15_000_000
    params = problem.sde.params
    assert math.isclose(params["sigma_omega"] * params["tau"], math.radians(10), rel_tol=1e-12)
    omega = problem.grid.axes[4]
    stationary = params["sigma_omega"] * math.sqrt(params["tau"] / 2)
    assert omega.hi == -omega.lo and abs(omega.hi / stationary - 3) < 0.01
    assert problem.scheme.on_the_fly and problem.controls.size == 9
    assert (problem.settings.hjb_method, problem.settings.bk_method) == (
        "mca-pi-otf", "kolmogorov-otf-gmres")


@pytest.mark.slow  # compiles the 5-D dynamics' on-the-fly module (20-40 s on 2 cores)
def test_policy_iteration_on_the_fly_equals_value_iteration_on_a_small_5d_grid():
    """``mca-pi-otf`` (the shipped file's solver) against Gauss-Seidel ``mca-vi`` on the stored
    chain of the same small 5-D grid: V within both bounds, the same policy, and U of that policy
    by ``kolmogorov-otf-gmres`` against ``kolmogorov`` on the stored chain."""
    stored = coarse_correlated_intercept(9, 30, 3, 5)
    on_the_fly = coarse_correlated_intercept(9, 30, 3, 5, storage="on-the-fly")
    options = SolveOptions(tol=1e-7, max_iterations=500_000)
    chain = build_chain(stored)
    vi = get_solver("mca-vi").solve(stored, chain, options=options)
    pi = get_solver("mca-pi-otf", problem=on_the_fly).solve(on_the_fly, options=options)
    assert vi.success and pi.success, (vi.message, pi.message)
    free = chain.free_mask()
    assert np.abs(pi.value - vi.value)[free].max() <= pi.error_bound + vi.error_bound
    np.testing.assert_array_equal(pi.policy, vi.policy)
    bk = SolveOptions(tol=1e-9, max_iterations=200_000)
    a = get_solver("kolmogorov").solve(stored, vi.policy, chain, options=bk)
    b = get_solver("kolmogorov-otf-gmres").solve(on_the_fly, pi.policy, options=bk)
    assert a.success and b.success
    assert np.max(np.abs(b.value - a.value)) <= a.error_bound + b.error_bound


@pytest.fixture(scope="module")
def correlated_controller():
    controller, hjb, bk = solve_segment(coarse_correlated_intercept())
    assert hjb.success and bk.success
    return controller


def test_the_controller_file_loads_its_own_problem_back(correlated_controller, tmp_path):
    """The file stores its problem with sorted keys, which puts sigma_omega = "sigma/tau" before
    tau: loading it must still give the same problem (it did not, before parameters could come
    in any order)."""
    from occtoolbox import SegmentController

    file = tmp_path / "correlated.npz"
    correlated_controller.save(file)
    loaded = SegmentController.load(file)
    assert loaded.problem.hash == correlated_controller.problem.hash
    assert loaded.problem.sde.params == correlated_controller.problem.sde.params


def test_the_turn_rate_is_observed_as_the_fifth_axis(correlated_controller):
    """observe() on 5-D segments: U, turn rate and acceleration at (r, phi, alpha, v_pursuer,
    omega_vehicle) equal the controller's own lookups, in both lookup modes."""
    from occtoolbox.intercept import Fleet, relative_state
    from occtoolbox.intercept.kernels import observe

    c = correlated_controller
    fleet = Fleet.from_controllers([c] * 2)
    np.testing.assert_array_equal(fleet.tau, c.problem.sde.params["tau"])
    rng = np.random.default_rng(5)
    runs = 300
    px, py, pth = rng.uniform(-50, 50, runs), rng.uniform(-50, 50, runs), rng.uniform(-7, 7, runs)
    gx, gy = px[:, None] + rng.uniform(-60, 60, (runs, 2)), py[:, None] + rng.uniform(-60, 60, (runs, 2))
    gth = rng.uniform(-7, 7, (runs, 2))
    gw = rng.uniform(-0.15, 0.15, (runs, 2))  # beyond the axis too: lookups clip it
    pv = rng.uniform(0.6, 1.4, runs)
    for linear in (False, True):
        U, turn, accel = (np.zeros((runs, 2)) for _ in range(3))
        inside = np.zeros((runs, 2), dtype=bool)
        observe(px, py, pth, pv, gx, gy, gth, gw, *fleet.tables, linear, np.ones(runs, dtype=bool),
                U, turn, accel, inside)
        rel = relative_state(px, py, pth, gx, gy, gth)
        lookup = "linear" if linear else "nearest"
        for j in range(2):
            x = np.vstack([rel[:, :, j], pv[None], gw[None, :, j]])
            control = c.control(x, lookup)
            np.testing.assert_allclose(U[:, j], c.expected_time(x, lookup), rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(turn[:, j], control[:, 0], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(accel[:, j], control[:, 1], rtol=1e-12, atol=1e-12)


def test_a_5d_segment_without_its_turn_rate_parameters_is_refused(correlated_controller,
                                                                  small_intercept):
    """check_fleet: a segment with the omega axis needs tau and sigma_omega (the simulator steers
    its vehicles with them), and 5-D cannot share one pursuer with 3-D; each one line."""
    from occtoolbox import ArgumentError
    from occtoolbox.intercept import check_fleet

    problem = correlated_controller.problem
    check_fleet([problem, problem])
    params = {k: v for k, v in problem.sde.params.items() if k != "tau"}
    with pytest.raises(ArgumentError, match=r"turn-rate axis omega needs .*\['tau', "
                                            r"'sigma_omega'\] in \[parameters\]; missing \['tau'\]"):
        check_fleet([replace(problem, sde=replace(problem.sde, params=params))])
    with pytest.raises(ArgumentError, match="differ in their axes"):
        check_fleet([problem, small_intercept])


def _scenario_5d():
    from occtoolbox.intercept import load_scenario

    scenario = load_scenario(path("five_vehicle_correlated_scenario.toml"))
    return replace(scenario, vehicles=tuple(replace(v, x=v.x / 3, y=v.y / 3)
                                            for v in scenario.vehicles))


def test_compiled_loop_equals_the_python_loop_with_correlated_steering(correlated_controller):
    """The whole simulation with the vehicles' turn rates as states: compiled loop against the
    stepwise loop, bit for bit (switch log, captures, supervisor state)."""
    from occtoolbox.intercept import SimulationOptions, simulate
    from occtoolbox.supervision.supervisor import SwitchingSupervisor

    scenario = _scenario_5d()
    opts = SimulationOptions(runs=60, seed=6, max_time=3000, dt=0.5, record_run=3)
    fast, slow = SwitchingSupervisor(scenario.p), StepwiseSupervisor(scenario.p)
    a = simulate(correlated_controller, scenario, opts, supervisor=fast)
    b = simulate(correlated_controller, scenario, opts, supervisor=slow)
    assert_same_simulation(a, b)
    assert a.uncaptured < opts.runs


def _headings(steering_rows, tau, sigma_omega, runs: int, steps: int, dt: float):
    """Heading change of two vehicles over ``steps`` steps of the simulator's Euler step, from the
    stationary turn rate, with the same noise: column 0 white, column 1 correlated."""
    from occtoolbox.intercept import Fleet
    from occtoolbox.intercept.kernels import advance

    sigma = np.full(2, math.radians(10))
    fleet = Fleet(1.0, np.full(2, 0.5), sigma, (), tau=np.array([math.inf, tau]),
                  sigma_omega=np.array([0.0, sigma_omega]))
    steering = fleet.steering(dt)
    np.testing.assert_allclose(steering, steering_rows)
    gw = fleet.initial_turn_rates(runs, 3)
    px, py, pth, pv = (np.zeros(runs) for _ in range(4))
    gx, gy, gth = (np.zeros((runs, 2)) for _ in range(3))
    rng = np.random.default_rng(11)
    running = np.ones(runs, dtype=bool)
    zero = np.zeros(runs)
    increments = []
    for _ in range(steps):
        before = gth.copy()
        advance(px, py, pth, pv, gx, gy, gth, gw, zero, zero, rng.standard_normal((runs, 2)),
                running, -math.inf, math.inf, fleet.v_g, steering, dt)
        increments.append(gth - before)
    return gth, np.array(increments)


def test_correlated_steering_keeps_the_papers_long_run_heading_diffusion():
    """With sigma_omega = sigma / tau the heading's variance grows as sigma^2 (t - tau (1 -
    exp(-t / tau))) (the OU closed form from a stationary start), so over t >> tau as the paper's
    white noise, sigma^2 t; while successive increments are correlated by exp(-dt / tau) instead of
    not at all. Monte Carlo of the simulator's own step, 20,000 runs, within 4 standard errors."""
    tau, dt, steps, runs = 10.0, 1.0, 300, 20_000
    sigma = math.radians(10)
    rows = [[sigma * math.sqrt(dt), 0.0, 0.0], [0.0, dt / tau, sigma / tau * math.sqrt(dt)]]
    heading, increments = _headings(rows, tau, sigma / tau, runs, steps, dt)
    t = steps * dt
    expected = [sigma ** 2 * t, sigma ** 2 * (t - tau * (1 - math.exp(-t / tau)))]
    for j in range(2):
        variance = float(np.var(heading[:, j]))
        assert abs(variance / expected[j] - 1) < 4 * math.sqrt(2 / runs) + 0.01, (j, variance)
    lag = [float(np.corrcoef(increments[100:-1, :, j].ravel(), increments[101:, :, j].ravel())[0, 1])
           for j in range(2)]
    assert abs(lag[0]) < 0.01
    assert abs(lag[1] - (1 - dt / tau)) < 0.01  # the Euler step's AR(1) coefficient


def test_a_white_noise_controller_can_fly_against_correlated_steering(small_intercept_controller):
    """``[simulation] steering_tau`` makes every vehicle steer correlated with sigma_omega = sigma
    / tau, whatever its segment models, and the pursuer still reaches them; a tau the Euler step
    cannot follow (dt >= tau) is refused, naming the key."""
    from occtoolbox import ArgumentError
    from occtoolbox.intercept import Fleet, load_scenario, simulate

    scenario = load_scenario(path("five_vehicle_scenario.toml"))
    scenario = replace(scenario, vehicles=tuple(replace(v, x=v.x / 3, y=v.y / 3)
                                                for v in scenario.vehicles))
    fleet = Fleet.from_controllers([small_intercept_controller])
    rows = fleet.steering(1.0, steering_tau=10.0)
    np.testing.assert_allclose(rows[0], [0.0, 0.1, fleet.sigma[0] / 10])
    base = replace(scenario.simulation, runs=40, seed=2, max_time=2000, record_run=None)
    white = simulate(small_intercept_controller, scenario, base)
    correlated = simulate(small_intercept_controller, scenario, replace(base, steering_tau=10.0))
    assert correlated.uncaptured < base.runs
    assert not np.array_equal(white.capture_time, correlated.capture_time, equal_nan=True)
    with pytest.raises(ArgumentError, match=r"steering_tau.*dt = 1.*lower \[simulation\] dt"):
        simulate(small_intercept_controller, scenario, replace(base, steering_tau=0.5))
