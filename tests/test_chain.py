"""Kushner-Dupuis chain construction: rates, reflection, wrap-around, consistency checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occtoolbox import SDE, Axis, Box, ControlSet, DynamicsError, Grid, SegmentProblem, build_chain


def make(drift, diffusion, axes, target=None, controls=(0.0,)):
    grid = Grid(axes)
    return SegmentProblem(
        grid, SDE(drift, diffusion), ControlSet(("u",), np.array(controls)[:, None]),
        target or Box.of(**{axes[0].name: (axes[0].hi, axes[0].hi)}),
    )


def test_rates_match_formula_and_edges_reflect():
    axes = (Axis("x", 0.0, 1.0, 5), Axis("y", 0.0, 2 * np.pi, 4, periodic=True))
    b = np.array([0.3, -0.2])
    s = np.array([0.5, 0.1])
    p = make(lambda x, u, q: b[:, None] * np.ones_like(x),
             lambda x, u, q: s[:, None] * np.ones_like(x), axes)
    ch = build_chain(p)
    h = p.grid.steps
    lam = np.array([s[0]**2 / (2 * h[0]**2) + 0.3 / h[0], s[0]**2 / (2 * h[0]**2),
                    s[1]**2 / (2 * h[1]**2), s[1]**2 / (2 * h[1]**2) + 0.2 / h[1]])
    interior = np.ravel_multi_index((2, 1), p.grid.shape)
    np.testing.assert_allclose(ch.dt[interior, 0], 1 / lam.sum())
    np.testing.assert_allclose(ch.prob[interior, 0], lam / lam.sum())
    lower = np.ravel_multi_index((0, 1), p.grid.shape)   # x = 0: the -x rate is dropped
    assert ch.prob[lower, 0, 1] == 0
    np.testing.assert_allclose(ch.dt[lower, 0], 1 / (lam.sum() - lam[1]))
    # periodic y wraps: state (2, 0) has its -y neighbour at (2, 3)
    s0 = np.ravel_multi_index((2, 0), p.grid.shape)
    assert ch.neighbours[s0, 3] == np.ravel_multi_index((2, 3), p.grid.shape)
    np.testing.assert_allclose(ch.prob.sum(axis=2), 1.0)


def test_inf_in_dynamics_is_reported_with_state():
    axes = (Axis("x", 0.0, 1.0, 5),)

    def drift(x, u, q):
        with np.errstate(divide="ignore"):
            return 1.0 / np.round(x - 0.5, 12)

    p = make(drift, lambda x, u, q: np.ones_like(x), axes)
    with pytest.raises(DynamicsError, match=r"drift is -?inf at state x=0\.5"):
        build_chain(p)


def test_state_that_cannot_move_is_reported():
    axes = (Axis("x", 0.0, 1.0, 5),)
    p = make(lambda x, u, q: np.where(x > 0.6, 1.0, 0.0), lambda x, u, q: np.zeros_like(x), axes)
    with pytest.raises(DynamicsError, match="cannot move under any control"):
        build_chain(p)


def test_bad_grid_arguments():
    from occtoolbox import ArgumentError

    with pytest.raises(ArgumentError, match="inverted"):
        Axis("x", 1.0, 0.0, 5)
    with pytest.raises(ArgumentError, match="full turn"):
        Axis("a", 0.0, 3.0, 5, periodic=True, units="rad")
    with pytest.raises(ArgumentError, match="exactly one of n or step"):
        Axis.from_units("x", 0, 1)


@pytest.mark.parametrize("name", ["multi_vehicle_intercept.toml", "brownian_exit_1d.toml",
                                  "double_integrator_2d.toml", "dubins_point.toml", "lqr_2d.toml"])
def test_numba_build_is_identical_to_numpy(name):
    """Bit for bit: the kernels do the numpy build's arithmetic in its order."""
    from occtoolbox.chains.chain import evaluate_fields, upwind_transitions
    from occtoolbox.definition.problem_file import load_problem
    from occtoolbox.problems import path

    problem = load_problem(path(name))
    fields = evaluate_fields(problem)
    for got, want in zip(upwind_transitions(problem, fields, kernels=True),
                         upwind_transitions(problem, fields, kernels=False), strict=True):
        np.testing.assert_array_equal(got, want)


def test_numba_build_handles_two_point_periodic_axes_and_still_states():
    """Periodic axes of 2 points (+h and -h are the same neighbour) and states that cannot move."""
    from occtoolbox.chains.chain import evaluate_fields, upwind_transitions

    grid = Grid((Axis("x", 0.0, 1.0, 5), Axis("t", 0.0, 2.0, 2, periodic=True)))
    problem = SegmentProblem(
        grid, SDE(lambda x, u, p: np.stack([np.where(x[0] > 0.6, 0.0, u[0] + 0 * x[0]),
                                            np.zeros(x.shape[1])]),
                  lambda x, u, p: np.zeros_like(x)),
        ControlSet.from_bounds({"u": (0.0, 1.0, 2)}), Box.of(x=(0.0, 0.0)))
    fields = evaluate_fields(problem)
    for got, want in zip(upwind_transitions(problem, fields, kernels=True),
                         upwind_transitions(problem, fields, kernels=False), strict=True):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("threshold", [0, 10**12], ids=["kernel", "numpy"])
def test_consistency_check_catches_bad_probabilities(threshold, monkeypatch):
    """The one-pass kernel and the numpy reductions find a negative probability, one above 1, and a
    row that does not sum to 1 (only on moving rows)."""
    from dataclasses import replace

    from occtoolbox.chains import chain as chain_module
    from occtoolbox.chains.chain import check_consistency

    monkeypatch.setattr(chain_module, "KERNEL_BUILD_MIN", threshold)
    problem = make(lambda x, u, q: np.full_like(x, 0.3), lambda x, u, q: np.full_like(x, 0.2),
                   (Axis("x", 0.0, 1.0, 30),), controls=(0.0, 0.1))
    chain = build_chain(problem)
    check_consistency(chain, problem)
    for value, match in ((-1e-9, "left"), (1.5, "left"), (0.7, "sum")):
        prob = chain.prob.copy()
        prob[7, 0, 0] = value
        with pytest.raises(DynamicsError, match=match):
            check_consistency(replace(chain, prob=prob), problem)
    prob = chain.prob.copy()
    dt = chain.dt.copy()
    prob[7, 0, :] = 0.3  # a row that does not sum to 1 is ignored where the control cannot move
    dt[7, 0] = np.inf
    check_consistency(replace(chain, prob=prob, dt=dt), problem)


def _corner_weights_numpy(grid, x):
    """The numpy form of Grid.corner_weights (the reference of its numba kernel)."""
    lower, weights = [], []
    for d, axis in enumerate(grid.axes):
        t = (axis.wrap(x[d]) - axis.lo) / axis.step
        if not axis.periodic:
            t = np.clip(t, 0.0, axis.n - 1)
        k = np.floor(t).astype(np.int64)
        if not axis.periodic:
            k = np.minimum(k, axis.n - 2)
        lower.append(k)
        weights.append(t - k)
    n, corners = x.shape[1], 2 ** grid.ndim
    index = np.empty((n, corners), dtype=np.int64)
    weight = np.empty((n, corners))
    for corner in range(corners):
        w = np.ones(n)
        idx = []
        for d, axis in enumerate(grid.axes):
            bit = (corner >> d) & 1
            k = lower[d] + bit
            idx.append(np.mod(k, axis.n) if axis.periodic else k)
            w = w * (weights[d] if bit else 1.0 - weights[d])
        index[:, corner] = np.ravel_multi_index(tuple(idx), grid.shape)
        weight[:, corner] = w
    return index, weight


def test_corner_weights_kernel_equals_numpy():
    """The numba corner weights equal the numpy arithmetic bit for bit: inside, on nodes, beyond
    bounded edges and several turns around periodic axes."""
    grid = Grid((Axis("r", 5.0, 204.0, 100), Axis("phi", -math.pi, math.pi, 72, True),
                 Axis("alpha", -math.pi, math.pi, 72, True)))
    rng = np.random.default_rng(0)
    x = np.vstack([rng.uniform(-20, 230, 5000), rng.uniform(-12, 12, 5000),
                   rng.uniform(-12, 12, 5000)])
    x[:, :200] = grid.coordinates()[:, rng.choice(grid.size, 200)]  # exactly on nodes
    want = _corner_weights_numpy(grid, x)
    got = grid.corner_weights(x)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
