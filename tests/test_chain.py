"""Kushner-Dupuis chain construction: rates, reflection, wrap-around, consistency checks."""

from __future__ import annotations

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
