"""Several step lengths on the semi-Lagrangian chain (``[scheme] courants``): the chain offers each
control held for each step, and V comes out far closer to the exact minimum time."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from occtoolbox import ProblemFileError
from occtoolbox.chains.chain import build_chain
from occtoolbox.chains.semi_lagrangian import shared_rungs
from occtoolbox.definition.problem_file import problem_from_dict, read_toml
from occtoolbox.definition.scheme import Scheme
from occtoolbox.errors import ArgumentError
from occtoolbox.problems import path
from occtoolbox.solving.segment import solve_segment

from reference_problems import double_integrator_time, states_outside_box

LADDER = [1, 2, 4, 8, 16, 32]


def _double_integrator(n: int, courants=None) -> dict:
    """The shipped double integrator without noise on an n x n grid, the accurate preset, U on the
    problem's own grid (no margins), so that U is the chain's."""
    data = read_toml(path("double_integrator_2d.toml"))
    data["parameters"]["sigma"] = 0.0
    data["axis"][0]["n"] = data["axis"][1]["n"] = n
    data["scheme"] = {"accuracy": "accurate", **({"courants": courants} if courants else {})}
    data["solver"]["bk_margin"] = {}
    return data


@pytest.mark.parametrize("courants, why", [
    ((2.0, 1.0), "increase"), ((1.0, 60.0), "at most 50"), ((1.0,) * 9, "at most 8"),
    ((0.0, 1.0), "positive"), ("1, 2", "list")])
def test_a_ladder_of_step_lengths_is_refused_unless_it_makes_sense(courants, why):
    with pytest.raises(ArgumentError, match=why):
        Scheme(name="semi-lagrangian", courants=courants)


def test_step_lengths_belong_to_the_stored_semi_lagrangian_chain():
    with pytest.raises(ArgumentError, match="semi-lagrangian"):
        Scheme(name="upwind", courants=(1.0, 2.0))
    data = _double_integrator(41, LADDER)
    data["scheme"] = {"accuracy": "fast", "courants": LADDER}
    with pytest.raises(ProblemFileError, match="scheme"):
        problem_from_dict(data)
    data["scheme"] = {"accuracy": "accurate", "courants": "fast"}
    with pytest.raises(ProblemFileError, match=r"scheme\.courants"):
        problem_from_dict(data)


def _assert_each_rung_is_its_own_chain(chain, courants, K: int, sigma: float = 0.0) -> None:
    """Actions ``l K ... (l + 1) K - 1`` of ``chain`` equal, to the bit, the chain of the 41^2
    double integrator with the one step ``courants[l]`` and at least a substep a cell."""
    for rung, courant in enumerate(courants):
        data = _double_integrator(41)
        data["parameters"]["sigma"] = sigma
        data["scheme"].update(courant=courant, substeps=max(4, math.ceil(courant)))
        single = build_chain(problem_from_dict(data))
        actions = slice(rung * K, (rung + 1) * K)
        np.testing.assert_array_equal(chain.prob[:, actions], single.prob)
        np.testing.assert_array_equal(chain.neighbours[:, actions], single.neighbours)
        np.testing.assert_array_equal(chain.dt[:, actions], single.dt)


def test_the_chain_of_several_step_lengths_is_each_steps_chain_side_by_side():
    """Actions ``l K + k``: control k held for the step of courants[l], the same transitions to
    the bit as the chain of that one step, with at least a substep a cell (6 on the rung of 6);
    the problem hash tells the two schemes apart."""
    ladder = problem_from_dict(_double_integrator(41, [1.5, 6.0]))
    chain = build_chain(ladder)
    K = ladder.controls.size
    assert chain.step_lengths == 2 and chain.n_controls == 2 * K
    _assert_each_rung_is_its_own_chain(chain, (1.5, 6.0), K)
    np.testing.assert_array_equal(chain.control_of(np.arange(2 * K)), np.tile(np.arange(K), 2))
    assert ladder.hash != problem_from_dict(_double_integrator(41)).hash


@pytest.mark.parametrize("sigma", [0.0, 0.5])
def test_steps_that_share_their_substeps_are_built_from_one_path_to_the_bit(sigma):
    """On the ladder [1, 2, ..., 32] the rungs 4 to 32 take one-cell substeps, and are read off
    the path of the rung of 32 (semi_lagrangian.shared_rungs); each is still the chain of its own
    step to the bit, with noise (branches, bridges) and without (the entry into the box)."""
    data = _double_integrator(41, LADDER)
    data["parameters"]["sigma"] = sigma
    ladder = problem_from_dict(data)
    rungs = [replace(ladder, scheme=ladder.scheme.with_courant(c)) for c in LADDER]
    assert shared_rungs(rungs) == [[2, 3, 4, 5], [0], [1]]
    _assert_each_rung_is_its_own_chain(build_chain(ladder), LADDER, ladder.controls.size, sigma)


def test_only_one_cell_substeps_of_uncapped_steps_are_shared():
    def rungs(courants, **scheme):
        data = _double_integrator(41, courants)
        data["scheme"].update(scheme)
        problem = problem_from_dict(data)
        return [replace(problem, scheme=problem.scheme.with_courant(c)) for c in courants]

    assert shared_rungs(rungs([1.5, 6.0])) == [[0], [1]]
    assert shared_rungs(rungs([4, 8, 12, 16])) == [[0, 1, 3], [2]]
    assert shared_rungs(rungs([8, 16], substeps=16)) == [[1], [0]]
    assert shared_rungs(rungs(LADDER, max_step=0.5)) == [[i] for i in range(len(LADDER))]


@pytest.mark.parametrize("method", ["mca-vi", "mca-lp"])
def test_every_stored_hjb_backend_solves_the_chain_of_several_step_lengths(method):
    """Value iteration and the LP against policy iteration on the 21^2 double integrator with the
    steps [1, 2, 4]: the same V (measured 0 and 2.9e-14 apart), controls in the policy and the
    chain's actions in info."""
    from occtoolbox.solving.registry import available_solvers, get_solver

    if method not in available_solvers("hjb"):
        pytest.skip(f"{method} is not installed")
    problem = problem_from_dict(_double_integrator(21, [1, 2, 4]))
    reference = get_solver("mca-pi").solve(problem)
    result = get_solver(method).solve(problem)
    assert result.success and reference.success
    np.testing.assert_allclose(result.value, reference.value, rtol=0, atol=1e-8)
    K = problem.controls.size
    assert result.policy.max() < K <= result.info["actions"].max()
    np.testing.assert_array_equal(result.policy, result.info["actions"] % K)


def test_step_lengths_bring_v_and_u_to_the_exact_minimum_time():
    """x'' = u, |u| <= 1, to the box [-0.05, 0.05]^2, 201^2 grid, against the closed form at 200
    seeded states: V within 2% at 96.5% of them with the step lengths [1, 2, ..., 32] (median
    +0.2%), 4% with the one step of courant 1.5 (median +4.5%). U, the chain's time of the
    actions the HJB chose, is V up to the policy's ties; the controller keeps the controls
    alone."""
    x = states_outside_box(0.8, 0.05, 200, seed=1)
    exact = double_integrator_time(x)
    within = {}
    for name, courants in (("one step", None), ("ladder", LADDER)):
        problem = problem_from_dict(_double_integrator(201, courants))
        controller, hjb, bk = solve_segment(problem)
        assert hjb.success and bk.success
        error = controller.value(x, "linear") / exact - 1.0
        within[name] = float(np.mean(np.abs(error) <= 0.02))
        if courants:
            actions = hjb.info["actions"]
            assert actions.max() >= problem.controls.size  # long steps were chosen
            np.testing.assert_array_equal(hjb.policy, actions % problem.controls.size)
            assert controller.policy_grid.max() < problem.controls.size
            free = ~problem.target_mask
            # the same chain and actions: U is V up to the ties the policy breaks (controls within
            # 4 tol = 4e-6 of the best per step, over a path's few hundred steps)
            np.testing.assert_allclose(controller.time_grid[free], controller.value_grid[free],
                                       rtol=0, atol=1e-4)  # measured 7.9e-6
            assert abs(float(np.median(error))) <= 0.005
    assert within["ladder"] >= 0.9, within
    assert within["one step"] <= 0.2, within


@pytest.mark.slow
def test_step_lengths_bring_the_still_vehicle_intercept_to_the_dubins_time():
    """The accurate intercept file with a still vehicle (v_G = sigma = 0), 100 x 72 x 72, against
    OMPL's Dubins shortest path at 40 seeded states whose path stays clear of r <= 5 (the states
    of docs/validation.md): V within 2% of T* at 97.5% of them with the step lengths [1, ..., 32]
    (median +0.46%, -1.2% to +2.0%), at 10% with one step (median +14.7%)."""
    pytest.importorskip("ompl")
    from occtoolbox.solving.registry import get_solver
    from occtoolbox.verification.validation import (
        _variant,
        dubins_intercept_states,
        ompl_intercept_time,
    )

    data = _variant("multi_vehicle_intercept_accurate.toml",
                    **{"parameters.sigma": 0.0, "parameters.v_G": 0.0})
    data["scheme"] = {"accuracy": "accurate", "courants": LADDER}
    problem = problem_from_dict(data)
    hjb = get_solver("mca-pi").solve(problem)
    assert hjb.success
    target = [(lo, hi) for _, lo, hi in problem.target.bounds]
    errors = []
    for x0 in dubins_intercept_states(40, seed_=7):
        exact, clear = ompl_intercept_time(x0, 1.0, 0.05, target, 5.0)
        if clear >= 5.0:
            value = problem.grid.interpolate(np.asarray(hjb.value), np.array(x0))[0]
            errors.append(value / exact - 1.0)
    errors = np.array(errors)
    assert errors.size >= 30
    assert np.mean(np.abs(errors) <= 0.02) >= 0.9, np.round(errors, 4)
    assert abs(float(np.median(errors))) <= 0.01
