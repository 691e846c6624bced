"""Multi-vehicle simulator: relative coordinates, capture, seeding, Theorem 1 on simulated runs."""

from __future__ import annotations

import importlib
import math
from dataclasses import replace

import numpy as np
import pytest

from occtoolbox import (
    ArgumentError,
    Pose,
    ProblemFileError,
    SimulationOptions,
    SwitchingSupervisor,
    load_scenario,
    simulate,
)
from occtoolbox.intercept import Scenario, relative_state


@pytest.fixture(scope="module")
def scenario(problems_dir):
    return load_scenario(problems_dir / "five_vehicle_scenario.toml")


def test_relative_state_matches_eqs_19_21():
    rel = relative_state(np.array([0.0]), np.array([0.0]), np.array([math.pi / 2]),
                         np.array([[0.0, 10.0]]), np.array([[10.0, 0.0]]),
                         np.array([[math.pi / 2, math.pi]]))
    np.testing.assert_allclose(rel[:, 0, 0], [10, 0, 0], atol=1e-12)       # dead ahead, same heading
    np.testing.assert_allclose(rel[:, 0, 1], [10, -math.pi / 2, math.pi / 2], atol=1e-12)


def test_shipped_scenario_matches_its_description(scenario, small_intercept_controller):
    rel = relative_state(np.array([scenario.pursuer.x]), np.array([scenario.pursuer.y]),
                         np.array([scenario.pursuer.heading]),
                         np.array([[v.x for v in scenario.vehicles]]),
                         np.array([[v.y for v in scenario.vehicles]]),
                         np.array([[v.heading for v in scenario.vehicles]]))
    r = rel[0, 0]
    assert (r < 204).sum() == 1 and r[0] < 204


def hand_pose(controller, r, phi_deg, alpha_deg):
    """A vehicle placed at relative state (r, phi, alpha) from a pursuer at the origin heading 0."""
    phi, alpha = math.radians(phi_deg), math.radians(alpha_deg)
    return Pose(r * math.cos(phi), r * math.sin(phi), alpha)


def test_capture_on_hand_built_poses(small_intercept_controller, scenario):
    c = small_intercept_controller
    base = replace(scenario, vehicles=(hand_pose(c, 10, 0, 0), hand_pose(c, 100, 90, 0)))
    res = simulate(c, base, SimulationOptions(runs=3, max_time=10))
    assert (res.capture_time == 0).all() and (res.captured_by == 0).all()
    # inside in r but heading not aligned (alpha = 90 deg): not captured at t = 0 (Fig. 2c)
    off = replace(scenario, vehicles=(hand_pose(c, 10, 0, 90),))
    res = simulate(c, off, SimulationOptions(runs=2, max_time=1))
    assert not (res.capture_time == 0).any()
    # boundary of the closed box counts (phi exactly at the edge of the coarse target, 15 deg)
    edge = replace(scenario, vehicles=(hand_pose(c, 10, 15, 30),))
    res = simulate(c, edge, SimulationOptions(runs=1, max_time=1))
    assert res.capture_time[0] == 0


def test_uncaptured_runs_are_counted(small_intercept_controller, scenario):
    res = simulate(small_intercept_controller, scenario, SimulationOptions(runs=20, max_time=3))
    s = res.summary()
    assert s["uncaptured"] == 20 and np.isnan(res.capture_time).all()


def test_same_seed_same_results(small_intercept_controller, scenario):
    opts = SimulationOptions(runs=50, seed=11, max_time=3000)
    a = simulate(small_intercept_controller, scenario, opts)
    b = simulate(small_intercept_controller, scenario, opts)
    np.testing.assert_array_equal(a.capture_time, b.capture_time)
    np.testing.assert_array_equal(a.switches, b.switches)
    c = simulate(small_intercept_controller, scenario, replace(opts, seed=12))
    assert not np.array_equal(a.capture_time, c.capture_time)


@pytest.mark.parametrize("lookup", ["nearest", "linear"])
def test_theorem_1_on_simulated_runs(small_intercept_controller, scenario, lookup):
    opts = SimulationOptions(runs=200, seed=1, max_time=4000, lookup=lookup, dt=0.5)
    res = simulate(small_intercept_controller, scenario, opts)
    assert res.uncaptured == 0
    assert res.log.theorem_a_holds(opts.runs).all()
    thr = 150.0
    res = simulate(small_intercept_controller, replace(scenario, threshold=thr), opts)
    from occtoolbox import switch_bound

    U0 = np.asarray(res.log.U_initial)
    bounds = np.array([switch_bound(U, thr, scenario.p) for U in U0])
    assert (res.switches <= bounds).all()
    assert (res.switches > 0).any()


class StepwiseSupervisor(SwitchingSupervisor):
    """The library's supervisor as any other object: simulate() drives it from Python, a step a call."""


def assert_same_simulation(a, b):
    """Two simulations equal bit for bit: times, captures, switches, the whole log and the record."""
    np.testing.assert_array_equal(a.capture_time, b.capture_time)
    np.testing.assert_array_equal(a.captured_by, b.captured_by)
    np.testing.assert_array_equal(a.switches, b.switches)
    for name in ("initial_active", "U_initial", "times", "runs", "from_index", "to_index", "U_from",
                 "U_reference", "U_to"):
        np.testing.assert_array_equal(np.asarray(getattr(a.log, name)),
                                      np.asarray(getattr(b.log, name)), err_msg=name)
    assert (a.record is None) == (b.record is None)
    for key in a.record or {}:
        if key == "switches":
            assert a.record[key] == b.record[key]
        else:
            np.testing.assert_array_equal(a.record[key], b.record[key], err_msg=key)
            assert a.record[key].shape == b.record[key].shape


@pytest.mark.parametrize("lookup", ["nearest", "linear"])
@pytest.mark.parametrize("switching, threshold", [(True, None), (True, 150.0), (False, None)])
def test_compiled_loop_equals_the_python_loop(small_intercept_controller, scenario, lookup,
                                              switching, threshold, monkeypatch):
    """The compiled simulation (rule (8) inside the kernel) against the loop that calls the supervisor
    object each step: same noise, same switches, same numbers, bit for bit; and it leaves the
    supervisor in the same state. Small chunks are forced so that event and record buffers refill."""
    opts = SimulationOptions(runs=150, seed=4, max_time=3000, lookup=lookup, dt=0.5, record_run=7)
    case = replace(scenario, threshold=threshold, switching=switching)
    fast = SwitchingSupervisor(case.p, threshold, switching)
    slow = StepwiseSupervisor(case.p, threshold, switching)
    a = simulate(small_intercept_controller, case, opts, supervisor=fast)
    b = simulate(small_intercept_controller, case, opts, supervisor=slow)
    assert_same_simulation(a, b)
    np.testing.assert_array_equal(fast.active, slow.active)
    np.testing.assert_array_equal(fast.reference, slow.reference)
    assert fast.n_controllers == slow.n_controllers == len(case.vehicles)
    assert a.uncaptured < opts.runs and (a.switches > 0).any() == switching
    module = importlib.import_module("occtoolbox.intercept.simulate")
    monkeypatch.setattr(module, "_CHUNK", 3)
    monkeypatch.setattr(module, "_EVENT_ROWS", 1)  # a switch in a step ends the call
    c = simulate(small_intercept_controller, case, replace(opts, record_run=None))
    d = simulate(small_intercept_controller, case, replace(opts, record_run=None),
                 supervisor=StepwiseSupervisor(case.p, threshold, switching))
    assert_same_simulation(c, d)


def test_compiled_loop_refuses_bad_expected_times_as_the_supervisor_does(small_intercept_controller,
                                                                          scenario):
    """A NaN in the table of expected times stops both loops with the supervisor's message."""
    good = small_intercept_controller
    broken = replace(good, time_grid=np.full(good.grid.size, np.nan))
    opts = SimulationOptions(runs=5, max_time=10)
    for supervisor in (SwitchingSupervisor(scenario.p), StepwiseSupervisor(scenario.p)):
        with pytest.raises(ArgumentError, match="expected times U must be >= 0"):
            simulate(broken, scenario, opts, supervisor=supervisor)


def test_no_switching_keeps_initial_segment(small_intercept_controller, scenario):
    res = simulate(small_intercept_controller, replace(scenario, switching=False),
                   SimulationOptions(runs=30, seed=2))
    assert (res.switches == 0).all()


BASE = """
problem = "{problem}"
[pursuer]
x = 0
y = 0
heading_deg = 0
[[vehicle]]
x = 100
y = 0
heading_deg = 0
[switching]
p = 0.05
[simulation]
runs = 10
"""


@pytest.mark.parametrize(
    ("old", "new", "key", "fix"),
    [
        ("p = 0.05", "p = 1.5", "switching.p", "(0, 1)"),
        ("runs = 10", "runs = 0", "simulation.runs", "positive integer"),
        ("runs = 10", "lookup = \"cubic\"", "simulation.lookup", "nearest"),
        ("heading_deg = 0\n[[vehicle]]", "[[vehicle]]", "pursuer.heading_deg", "missing"),
        ("[switching]", "[switch]", "switch", "unknown key"),
        ("runs = 10", "runs = 10\nspeed = 2", "simulation.speed", "unknown key"),
        ("problem = \"{problem}\"", "problem = \"nope.toml\"", "problem", "does not exist"),
    ],
)
def test_bad_scenario_files(tmp_path, problems_dir, old, new, key, fix):
    text = BASE.replace(old, new).replace("{problem}", str(problems_dir / "brownian_exit_1d.toml"))
    f = tmp_path / "s.toml"
    f.write_text(text)
    with pytest.raises(ProblemFileError) as info:
        load_scenario(f)
    msg = str(info.value)
    assert str(f) in msg and f"key '{key}'" in msg and fix in msg, msg


def test_scenario_needs_intercept_parameters(tmp_path, problems_dir):
    from occtoolbox import ArgumentError, load_problem, solve_segment

    c, _, _ = solve_segment(load_problem(problems_dir / "brownian_exit_1d.toml"))
    sc = Scenario(problems_dir / "brownian_exit_1d.toml", Pose(0, 0, 0), (Pose(1, 0, 0),))
    with pytest.raises(ArgumentError, match="v_A"):
        simulate(c, sc)


def test_a_time_step_beyond_max_time_is_refused():
    """dt > max_time leaves no step: every run would be reported as not captured."""
    from occtoolbox import ArgumentError

    with pytest.raises(ArgumentError, match="at most max_time"):
        SimulationOptions(dt=10.0, max_time=5.0)
