"""SwitchingSupervisor: rule (8) on scripted U traces, bounds (9), Theorem 1(a), bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occtoolbox import (
    ArgumentError,
    DimensionError,
    SwitchingSupervisor,
    conservative_switch_bound,
    switch_bound,
)


def brute_force(trace: np.ndarray, p: float, threshold=None):
    """Independent scalar re-implementation of rule (8) for one run."""
    active = int(np.argmin(trace[0]))
    ref = trace[0, active]
    events = []
    for t in range(1, trace.shape[0]):
        if threshold is not None and ref <= threshold:
            continue
        m = min(trace[t, active], ref)
        best, best_j = math.inf, None
        for j in range(trace.shape[1]):
            if j != active and m > 0 and (m - trace[t, j]) / m >= p and trace[t, j] < best:
                best, best_j = trace[t, j], j
        if best_j is not None:
            events.append((t, active, best_j))
            active, ref = best_j, trace[t, best_j]
    return events


def run(trace, p, threshold=None):
    sup = SwitchingSupervisor(p, threshold)
    sup.start(trace[0])
    for t in range(1, trace.shape[0]):
        sup.update(t, trace[t])
    return [(int(t), int(i), int(j)) for t, i, j in
            zip(sup.log.times, sup.log.from_index, sup.log.to_index, strict=True)], sup


def test_switches_exactly_where_rule_first_holds():
    # U_0 starts best. At t=2, U_1 = 0.95 * min(U_0(t), U_0(0)) exactly: (8) holds with equality.
    trace = np.array([
        [100.0, 104.0, 120.0],
        [99.0, 95.0, 120.0],    # (99 - 95)/99 = 0.0404 < 0.05: no switch
        [100.0, 95.0, 120.0],   # min(100, 100) = 100, (100 - 95)/100 = 0.05: switch 0 -> 1
        [90.0, 94.0, 80.0],     # ref 95, (94-80)/94 = 0.149: switch 1 -> 2 (smallest U_j)
        [10.0, 94.0, 79.0],     # from 2: min(79, 80) = 79, (79 - 10)/79: switch 2 -> 0
    ])
    events, sup = run(trace, 0.05)
    assert events == [(2, 0, 1), (3, 1, 2), (4, 2, 0)]
    assert events == brute_force(trace, 0.05)
    assert sup.log.theorem_a_holds(1).all()


def test_uses_min_of_current_and_switch_time_value():
    # U_0 rises after the start; (8) is measured against min(U_0(t), U_0(tau^s)) = U_0(0) = 100.
    trace = np.array([[100.0, 110.0], [200.0, 96.0], [200.0, 95.0]])
    events, _ = run(trace, 0.05)
    assert events == [(2, 0, 1)]


def test_random_traces_match_brute_force():
    rng = np.random.default_rng(3)
    for _ in range(200):
        trace = np.abs(rng.normal(100, 30, size=(40, 4))).cumsum(axis=0)[::-1] / 10
        p = float(rng.uniform(0.01, 0.5))
        thr = float(rng.uniform(1, 50)) if rng.random() < 0.5 else None
        events, sup = run(trace, p, thr)
        assert events == brute_force(trace, p, thr)
        assert sup.log.theorem_a_holds(1).all()


def test_threshold_stops_switching_and_bound_holds():
    rng = np.random.default_rng(5)
    trace = rng.uniform(1, 100, size=(500, 6))
    thr = 5.0
    events, _sup = run(trace, 0.1, thr)
    u0 = trace[0].min()
    assert len(events) <= switch_bound(u0, thr, 0.1)


def test_bounds_closed_form():
    # paper form: 1 + ceil(ln(U_/U0) / ln(1-p))
    assert switch_bound(100.0, 10.0, 0.5) == 1 + math.ceil(math.log(0.1) / math.log(0.5))
    assert conservative_switch_bound(14.268, 454.69, 0.05) == 69
    # ratio 0.95^63 gives exactly the paper's 64
    assert conservative_switch_bound(0.95**63 * 1.0001, 1.0, 0.05) == 64


@pytest.mark.parametrize("p", [0.0, 1.0, -0.1, 1.5])
def test_bad_p(p):
    with pytest.raises(ArgumentError, match=r"\(0, 1\)"):
        SwitchingSupervisor(p)


def test_bad_inputs():
    sup = SwitchingSupervisor(0.1)
    with pytest.raises(ArgumentError, match="start"):
        sup.update(1, [1.0, 2.0])
    with pytest.raises(DimensionError, match="N >= 1"):
        sup.start(np.zeros((3, 0)))
    with pytest.raises(ArgumentError, match=">= 0"):
        sup.start([1.0, -2.0])
    sup.start([[1.0, 2.0]])
    with pytest.raises(DimensionError, match="expected"):
        sup.update(1, [[1.0, 2.0, 3.0]])
    with pytest.raises(ArgumentError, match="threshold"):
        SwitchingSupervisor(0.1, threshold=-1)
