"""Problems travel to other processes: they pickle with the standard library, small, without their
chain, and a worker process solves them to the same numbers."""

from __future__ import annotations

import multiprocessing
import pickle
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from occtoolbox import build_chain, load_problem, solve_segment
from occtoolbox.problems import path

from reference_problems import coarse_intercept

SHIPPED = ["brownian_exit_1d.toml", "boat_current_2d.toml", "double_integrator_2d.toml",
           "dubins_point.toml", "lqr_2d.toml",
           "multi_vehicle_intercept.toml", "multi_vehicle_intercept_accurate.toml",
           "intercept_slow_calm.toml", "intercept_fast_erratic.toml"]


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_problems_pickle_small_and_equal(name):
    problem = load_problem(path(name))
    data = pickle.dumps(problem)
    assert len(data) < 64_000  # the definition, not grids, masks or the chain
    copy = pickle.loads(data)
    assert copy.hash == problem.hash and copy.scheme == problem.scheme
    assert dict(copy.definition) == dict(problem.definition)
    x = problem.coordinates[:, :: max(1, problem.grid.size // 500)]
    for u in problem.controls.values:
        for a, b in zip(problem.sde.evaluate(x, u), copy.sde.evaluate(x, u), strict=True):
            np.testing.assert_array_equal(a, b)


def test_a_built_chain_does_not_travel():
    problem = coarse_intercept(20, "pickle")
    before = len(pickle.dumps(problem))
    chain = build_chain(problem)  # fills the problem's cached coordinates and masks
    assert chain.nbytes > 100 * before
    assert len(pickle.dumps(problem)) == before


def _expected_times(problem):
    _, _, bk = solve_segment(problem)
    return bk.value


def test_a_worker_process_solves_to_the_same_numbers():
    problem = coarse_intercept(12, "worker")
    local = _expected_times(problem)
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        remote = pool.submit(_expected_times, problem).result(timeout=300)
    np.testing.assert_array_equal(local, remote)
