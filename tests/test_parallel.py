"""The numba prange kernels are race-free: bitwise-equal results across repeats and thread counts."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from occtoolbox import build_chain
from occtoolbox.solvers import kernels


def run_kernels(chain, V):
    n, J = chain.n_states, chain.neighbours.shape[1]
    policy = np.zeros(n, dtype=np.int64)
    rate = np.empty(n)
    free = chain.free_mask(hjb=True)
    kernels.bellman_residual(V, chain.prob, chain.neighbours, chain.dt, chain.cost_dt,
                             chain.discount, free, policy, rate)
    w, d, rhs = np.empty((n, J)), np.empty(n), np.empty(n)
    kernels.policy_system(policy, chain.prob, chain.neighbours, chain.dt, chain.cost_dt,
                          chain.discount, free, chain.boundary_values(), w, d, rhs)
    out = np.empty(n)
    kernels.matvec(w, chain.neighbours, d, V, out)
    z = np.zeros(n)
    kernels.prolong_add(np.arange(n) % 7, np.arange(7.0), z)
    return policy, rate, w, d, rhs, out, z


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 threads")
def test_parallel_kernels_are_deterministic(small_intercept):
    chain = build_chain(small_intercept)
    V = np.random.default_rng(1).uniform(0, 500, chain.n_states)
    results = []
    before = numba.get_num_threads()
    try:
        for threads in (1, 2, 2, 1):
            numba.set_num_threads(threads)
            results.append(run_kernels(chain, V))
    finally:
        numba.set_num_threads(before)
    for other in results[1:]:
        for a, b in zip(results[0], other, strict=True):
            np.testing.assert_array_equal(a, b)


@pytest.mark.skipif(numba.config.NUMBA_NUM_THREADS < 2, reason="needs 2 threads")
def test_parallel_simulation_is_deterministic(small_intercept_controller, problems_dir):
    from occtoolbox import SimulationOptions, load_scenario, simulate

    scenario = load_scenario(problems_dir / "five_vehicle_scenario.toml")
    opts = SimulationOptions(runs=64, seed=3, max_time=2000)
    before = numba.get_num_threads()
    try:
        out = []
        for threads in (1, 2):
            numba.set_num_threads(threads)
            out.append(simulate(small_intercept_controller, scenario, opts))
    finally:
        numba.set_num_threads(before)
    np.testing.assert_array_equal(out[0].capture_time, out[1].capture_time)
    np.testing.assert_array_equal(out[0].switches, out[1].switches)
