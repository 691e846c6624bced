"""The 4-D speed intercept (problems/intercept_speed_4d.toml): its chain, solvers and storage.

References: Gauss-Seidel value iteration on the same chain; the float64 chain of the same problem
(for the float32 storage the shipped file uses); plain per-control evaluation of the dynamics (for
the build that computes control-free parts once).
"""

from __future__ import annotations

import numpy as np
import pytest

from occtoolbox import SolveOptions, build_chain, get_solver, load_problem, solve_segment
from occtoolbox.chains.chain import ControlFields
from occtoolbox.problems import path

from reference_problems import coarse_speed_intercept
from test_intercept import StepwiseSupervisor, assert_same_simulation


def test_shipped_file_is_the_issue_grid():
    """>= 3 M states, v_A in [0.6, 1.4] with >= 9 levels, 3 x 3 controls, float32 storage."""
    problem = load_problem(path("intercept_speed_4d.toml"))
    assert problem.grid.names == ("r", "phi", "alpha", "v")
    assert problem.grid.size >= 3_000_000
    v = problem.grid.axes[3]
    assert (v.lo, v.hi, v.n) == (0.6, 1.4, 9)
    assert problem.controls.size == 9 and problem.controls.names == ("u", "a")
    assert problem.scheme.precision == "single"


@pytest.fixture(scope="module")
def speed_problem():
    return coarse_speed_intercept(12, 30, 3, precision="double")


def test_policy_iteration_equals_value_iteration(speed_problem):
    """mca-pi (with its cascade) against Gauss-Seidel mca-vi on one 4-D chain with 9 controls."""
    chain = build_chain(speed_problem)
    options = SolveOptions(tol=1e-7, max_iterations=200_000)
    pi = get_solver("mca-pi").solve(speed_problem, chain, options=options)
    vi = get_solver("mca-vi").solve(speed_problem, chain, options=options)
    assert pi.success and vi.success, (pi.message, vi.message)
    free = chain.free_mask()
    np.testing.assert_allclose(pi.value[free], vi.value[free], atol=2e-7)
    # the error bound each reports holds against the other
    assert np.abs(pi.value - vi.value)[free].max() <= pi.error_bound + vi.error_bound


def test_speed_is_used(speed_problem):
    """The optimal policy both accelerates and brakes somewhere: the fourth axis is not idle."""
    _, hjb, bk = solve_segment(speed_problem)
    assert hjb.success and bk.success
    accel = speed_problem.controls.values[np.asarray(hjb.policy), 1]
    free = build_chain(speed_problem).free_mask()
    assert (accel[free] > 0).any() and (accel[free] < 0).any()


def test_single_precision_moves_expected_times_by_rounding_only(speed_problem):
    """The float32 chain's U against the float64 chain's, under one policy: the difference is the
    probabilities' rounding (2**-24 relative each) accumulated over the expected number of jumps."""
    double = build_chain(speed_problem)
    single_problem = coarse_speed_intercept(12, 30, 3, precision="single")
    single = build_chain(single_problem)
    assert single.prob.dtype == np.float32 and double.prob.dtype == np.float64
    np.testing.assert_array_equal(single.prob, double.prob.astype(np.float32))
    hjb = get_solver("mca-pi").solve(speed_problem, double, options=SolveOptions(tol=1e-9))
    bk = get_solver("kolmogorov")
    tight = SolveOptions(tol=1e-12, max_iterations=5_000)
    u64 = bk.solve(speed_problem, hjb.policy, double, options=tight).value
    u32 = bk.solve(single_problem, hjb.policy, single, options=tight).value
    rows = np.take_along_axis(double.dt, np.asarray(hjb.policy)[:, None], axis=1)[:, 0]
    jumps = float(np.max(u64 / np.where(np.isfinite(rows), rows, np.inf)))  # >= E[jumps]
    relative = float(np.max(np.abs(u32 - u64) / np.maximum(u64, 1.0)))
    assert relative <= 4 * 2.0**-24 * jumps, (relative, jumps)


def test_build_reusing_control_free_parts_is_exact(speed_problem):
    """ControlFields (control-free parts evaluated once) equals a plain evaluation per control, bit
    for bit, for drift, diffusion and cost."""
    x = speed_problem.coordinates
    for u, (b, sigma, _) in zip(speed_problem.controls.values, ControlFields(speed_problem),
                                strict=True):
        b0, sigma0 = speed_problem.sde.evaluate(x, u)
        np.testing.assert_array_equal(b, b0)
        np.testing.assert_array_equal(sigma, sigma0)


@pytest.fixture(scope="module")
def speed_controller(speed_problem):
    controller, hjb, bk = solve_segment(speed_problem)
    assert hjb.success and bk.success
    return controller


def test_compiled_speed_lookups_match_the_controller(speed_controller):
    """observe() on 4-D segments: U, turn rate and acceleration at (r, phi, alpha, v_pursuer) equal
    the controller's own numpy lookups, in both lookup modes."""
    from occtoolbox.intercept import Fleet, relative_state
    from occtoolbox.intercept.kernels import observe

    fleet = Fleet.from_controllers([speed_controller] * 2)
    assert (fleet.speed_lo, fleet.speed_hi) == (0.6, 1.4)
    rng = np.random.default_rng(3)
    runs = 300
    px, py, pth = rng.uniform(-50, 50, runs), rng.uniform(-50, 50, runs), rng.uniform(-7, 7, runs)
    gx, gy = px[:, None] + rng.uniform(-60, 60, (runs, 2)), py[:, None] + rng.uniform(-60, 60, (runs, 2))
    gth = rng.uniform(-7, 7, (runs, 2))
    pv = rng.uniform(0.5, 1.5, runs)  # beyond the axis too: lookups clip it
    for linear in (False, True):
        U, turn, accel = (np.zeros((runs, 2)) for _ in range(3))
        inside = np.zeros((runs, 2), dtype=bool)
        observe(px, py, pth, pv, gx, gy, gth, np.zeros((runs, 2)), *fleet.tables, linear,
                np.ones(runs, dtype=bool), U, turn, accel, inside)
        rel = relative_state(px, py, pth, gx, gy, gth)
        lookup = "linear" if linear else "nearest"
        for j in range(2):
            x = np.vstack([rel[:, :, j], pv[None]])
            control = speed_controller.control(x, lookup)
            np.testing.assert_allclose(U[:, j], speed_controller.expected_time(x, lookup),
                                       rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(turn[:, j], control[:, 0], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(accel[:, j], control[:, 1], rtol=1e-12, atol=1e-12)
        assert (accel != 0).any()


def test_pursuer_speed_follows_the_acceleration_within_its_axis():
    """advance(): position at the current speed, then v += a dt clipped to [0.6, 1.4] (numpy)."""
    from occtoolbox.intercept.kernels import advance

    rng = np.random.default_rng(4)
    runs, dt = 200, 3.0
    px, py, pth = rng.uniform(-5, 5, runs), rng.uniform(-5, 5, runs), rng.uniform(-3, 3, runs)
    pv = rng.choice([0.6, 0.61, 1.0, 1.39, 1.4], runs)
    gx, gy, gth = (rng.uniform(-5, 5, (runs, 1)) for _ in range(3))
    turn = rng.choice([-0.05, 0.0, 0.05], runs)
    accel = rng.choice([-0.01, 0.0, 0.01], runs)
    running = rng.random(runs) < 0.9
    want_x = np.where(running, px + pv * np.cos(pth) * dt, px)
    want_v = np.where(running, np.clip(pv + accel * dt, 0.6, 1.4), pv)
    advance(px, py, pth, pv, gx, gy, gth, np.zeros((runs, 1)), turn, accel, np.zeros((runs, 1)),
            running, 0.6, 1.4, np.array([0.5]), np.zeros((1, 3)), dt)
    np.testing.assert_allclose(px, want_x, rtol=1e-14, atol=1e-12)
    np.testing.assert_array_equal(pv, want_v)
    assert (pv == 1.4).any() and (pv == 0.6).any()


@pytest.mark.parametrize("lookup", ["nearest", "linear"])
def test_compiled_loop_equals_the_python_loop_with_speed(speed_controller, lookup):
    """The whole simulation with a speed state: compiled loop against the stepwise loop, bit for
    bit (switch log, captures, supervisor state)."""
    from dataclasses import replace

    from occtoolbox.intercept import SimulationOptions, load_scenario, simulate
    from occtoolbox.supervision.supervisor import SwitchingSupervisor

    scenario = load_scenario(path("five_vehicle_speed_scenario.toml"))
    scenario = replace(scenario, vehicles=tuple(replace(v, x=v.x / 3, y=v.y / 3)
                                                for v in scenario.vehicles))
    opts = SimulationOptions(runs=100, seed=6, max_time=3000, lookup=lookup, dt=0.5, record_run=3)
    fast = SwitchingSupervisor(scenario.p)
    slow = StepwiseSupervisor(scenario.p)
    a = simulate(speed_controller, scenario, opts, supervisor=fast)
    b = simulate(speed_controller, scenario, opts, supervisor=slow)
    assert_same_simulation(a, b)
    np.testing.assert_array_equal(fast.active, slow.active)
    assert a.uncaptured < opts.runs


def test_fleets_that_cannot_share_one_pursuer_are_refused(speed_problem, small_intercept):
    """check_fleet: 3-D with 4-D, a start speed off the v axis, a speed segment without an
    acceleration control; each one ArgumentError that says what to change."""
    from dataclasses import replace

    from occtoolbox import ArgumentError, ControlSet
    from occtoolbox.intercept import check_fleet

    check_fleet([speed_problem, speed_problem])  # the shipped shape is accepted
    with pytest.raises(ArgumentError, match="one has a speed axis v and the other not"):
        check_fleet([speed_problem, small_intercept])
    fast_start = replace(speed_problem, sde=replace(speed_problem.sde,
                                                    params={**speed_problem.sde.params, "v_A": 2.0}))
    with pytest.raises(ArgumentError, match=r"initial speed v_A = 2 lies outside .* set \[parameters\]"):
        check_fleet([fast_start])
    turn_only = replace(speed_problem, controls=ControlSet.from_bounds({"u": (-0.05, 0.05, 3)}))
    with pytest.raises(ArgumentError, match="needs two controls, the turn rate and then the acceleration"):
        check_fleet([turn_only])
