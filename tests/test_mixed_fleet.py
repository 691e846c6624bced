"""Mixed fleets: each vehicle its own segment problem, one supervisor (issue 14).

References: the numpy functions ``relative_state``, ``Box.contains`` and the controllers' lookups
for the compiled observation; a numpy Euler step for the compiled motion; the shared-controller
simulation for a fleet of identical vehicles; straight-line motion in closed form for vehicles
without noise.
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from occtoolbox import ArgumentError, Pose, SimulationOptions, load_scenario, simulate, solve_segment
from occtoolbox.intercept import Fleet, Scenario, load_fleet, relative_state
from occtoolbox.intercept.kernels import advance, observe


@pytest.fixture(scope="module")
def other_controller():
    """A second kind of vehicle on another grid: faster, noisier, a 20-degree grid."""
    from reference_problems import coarse_intercept

    controller, hjb, bk = solve_segment(coarse_intercept(16, "fast_noisy", step=20, v_G=0.7,
                                                         sigma="20*pi/180"))
    assert hjb.success and bk.success
    return controller


@pytest.fixture(scope="module")
def still_controller():
    """A vehicle that neither moves nor turns: v_G = 0, sigma = 0."""
    from reference_problems import coarse_intercept

    controller, hjb, bk = solve_segment(coarse_intercept(20, "still", v_G=0, sigma=0))
    assert hjb.success and bk.success
    return controller


def _random_poses(rng, runs, n):
    px, py, pth = rng.uniform(-50, 50, runs), rng.uniform(-50, 50, runs), rng.uniform(-7, 7, runs)
    gx = px[:, None] + rng.uniform(-30, 30, (runs, n))
    gy = py[:, None] + rng.uniform(-30, 30, (runs, n))
    return px, py, pth, gx, gy, rng.uniform(-7, 7, (runs, n))


@pytest.mark.parametrize("lookup", ["nearest", "linear"])
def test_compiled_observation_matches_reference_functions(small_intercept_controller,
                                                          other_controller, lookup):
    """Each vehicle's column of the compiled kernel equals its own controller's numpy lookups."""
    fleet_of = [small_intercept_controller, other_controller, small_intercept_controller]
    fleet = Fleet.from_controllers(fleet_of)
    rng = np.random.default_rng(0)
    runs, n = 400, len(fleet_of)
    px, py, pth, gx, gy, gth = _random_poses(rng, runs, n)
    U, u, accel = np.zeros((runs, n)), np.zeros((runs, n)), np.ones((runs, n))
    inside = np.zeros((runs, n), dtype=bool)
    pv = np.full(runs, fleet.v_a)
    observe(px, py, pth, pv, gx, gy, gth, np.zeros((runs, n)), *fleet.tables, lookup == "linear",
            np.ones(runs, dtype=bool), U, u, accel, inside)
    np.testing.assert_array_equal(accel, 0.0)  # 3-D segments: the pursuer keeps its speed
    rel = relative_state(px, py, pth, gx, gy, gth)
    for j, c in enumerate(fleet_of):
        x = rel[:, :, j]
        np.testing.assert_allclose(U[:, j], c.expected_time(x, lookup), rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(u[:, j], c.control(x, lookup), rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(inside[:, j], c.problem.target.contains(c.grid, x))
    assert inside[:, 0].any() and inside[:, 1].any()
    # the two kinds really differ, so a shared table would have failed above
    assert not np.allclose(U[:, 0], other_controller.expected_time(rel[:, :, 0], lookup))


def test_compiled_motion_matches_numpy_step(small_intercept_controller, other_controller,
                                            still_controller):
    """Each vehicle moves with its own v_G and sigma; the pursuer with the shared v_A."""
    fleet_of = [still_controller, small_intercept_controller, other_controller]
    fleet = Fleet.from_controllers(fleet_of)
    np.testing.assert_array_equal(fleet.v_g, [0.0, 0.5, 0.7])
    np.testing.assert_allclose(fleet.sigma, np.radians([0, 10, 20]), rtol=1e-15)
    rng = np.random.default_rng(1)
    runs, dt = 300, 0.7
    px, py, pth, gx, gy, gth = _random_poses(rng, runs, 3)
    u = rng.choice([-0.05, 0.0, 0.05], runs)
    noise = rng.standard_normal((runs, 3))
    running = rng.random(runs) < 0.8
    want = [a.copy() for a in (px, py, pth, gx, gy, gth)]
    r = running
    want[0][r] += fleet.v_a * np.cos(pth[r]) * dt
    want[1][r] += fleet.v_a * np.sin(pth[r]) * dt
    want[2][r] += u[r] * dt
    want[3][r] += fleet.v_g * np.cos(gth[r]) * dt
    want[4][r] += fleet.v_g * np.sin(gth[r]) * dt
    want[5][r] += fleet.sigma * math.sqrt(dt) * noise[r]
    pv = np.full(runs, fleet.v_a)
    gw = np.zeros((runs, 3))
    advance(px, py, pth, pv, gx, gy, gth, gw, u, np.zeros(runs), noise, running, fleet.speed_lo,
            fleet.speed_hi, fleet.v_g, fleet.steering(dt), dt)
    np.testing.assert_array_equal(gw, 0.0)  # white steering: no turn-rate state
    np.testing.assert_array_equal(pv, fleet.v_a)
    for got, ref in zip((px, py, pth, gx, gy, gth), want, strict=True):
        np.testing.assert_allclose(got, ref, rtol=1e-14, atol=1e-12)


def test_identical_fleet_equals_shared_controller(small_intercept_controller, problems_dir):
    """Five distinct controller objects with the same contents give exactly the shared result."""
    scenario = load_scenario(problems_dir / "five_vehicle_scenario.toml")
    c = small_intercept_controller
    copies = [replace(c) for _ in scenario.vehicles]
    assert len({id(k) for k in copies}) == len(copies)
    options = SimulationOptions(runs=200, seed=5, max_time=2000)
    shared = simulate(c, scenario, options)
    mixed = simulate(copies, scenario, options)
    np.testing.assert_array_equal(mixed.capture_time, shared.capture_time)
    np.testing.assert_array_equal(mixed.switches, shared.switches)
    np.testing.assert_array_equal(mixed.captured_by, shared.captured_by)
    assert shared.captured.sum() > 100


def test_still_vehicle_stays_and_calm_vehicle_drives_straight(small_intercept_controller,
                                                              still_controller):
    """v_G = 0, sigma = 0: the vehicle stays where it started. A vehicle with sigma = 0 and v_G =
    0.5 drives in a straight line at 0.5 (closed form), while they share one supervisor."""
    from reference_problems import coarse_intercept

    calm, _, _ = solve_segment(coarse_intercept(20, "calm", sigma=0))
    start = (Pose(300.0, 40.0, 1.0), Pose(-250.0, 100.0, -2.0), Pose(0.0, 400.0, 0.3))
    scenario = Scenario(None, Pose(0, 0, 0), start)
    options = SimulationOptions(runs=5, seed=3, max_time=200, dt=0.5, record_run=2)
    res = simulate([still_controller, calm, small_intercept_controller], scenario, options)
    traj = res.record["vehicles"]                            # (steps, vehicles, 2)
    t = res.record["t"]
    assert len(t) > 100
    np.testing.assert_array_equal(traj[:, 0], np.tile([300.0, 40.0], (len(t), 1)))
    v = start[1]
    line = np.stack([v.x + 0.5 * t * math.cos(v.heading), v.y + 0.5 * t * math.sin(v.heading)], 1)
    np.testing.assert_allclose(traj[:, 1], line, atol=1e-9)
    # the noisy vehicle does turn: its path is not a straight line
    w = start[2]
    straight = np.stack([w.x + 0.5 * t * math.cos(w.heading), w.y + 0.5 * t * math.sin(w.heading)], 1)
    assert np.abs(traj[:, 2] - straight).max() > 1.0


@pytest.fixture()
def fleet_files(tmp_path):
    """A coarse base problem and a function writing variants of it and scenarios naming them."""
    from reference_problems import coarse_intercept_text

    base = coarse_intercept_text()

    def variant(name, old="", new=""):
        path = tmp_path / f"{name}.toml"
        path.write_text(base.replace(old, new) if old else base)
        return path

    def scenario(problems, shared="base.toml"):
        lines = [f'problem = "{shared}"' if shared else "",
                 "[pursuer]", "x = 0", "y = 0", "heading_deg = 0"]
        for i, name in enumerate(problems):
            lines += ["[[vehicle]]", f"x = {150 + 40 * i}", f"y = {30 * i}", "heading_deg = 90"]
            if name:
                lines.append(f'problem = "{name}"')
        lines += ["[simulation]", "runs = 50", "max_time = 1500"]
        path = tmp_path / "fleet.toml"
        path.write_text("\n".join(lines) + "\n")
        return path

    variant("base")
    return variant, scenario


def test_scenario_file_per_vehicle_problems(fleet_files, tmp_path, monkeypatch):
    """Vehicles name their own problems; equal problems are solved once; a fleet of copies of the
    shared problem simulates exactly as the shared scenario."""
    monkeypatch.setenv("OCCTOOLBOX_CACHE", str(tmp_path / "cache"))
    variant, scenario = fleet_files
    variant("copy")
    variant("fast", "v_G = 0.5", "v_G = 0.7")
    sc = load_scenario(scenario(["copy.toml", None, "fast.toml"]))
    assert [p.name for p in sc.problems] == ["copy.toml", "base.toml", "fast.toml"]
    controllers, solved = load_fleet(sc)
    assert len(solved) == 2                       # base and copy share one hash, one solve
    assert controllers[0] is controllers[1] and controllers[2] is not controllers[0]
    assert float(controllers[2].problem.sde.params["v_G"]) == 0.7
    same = load_scenario(scenario(["copy.toml", None, "copy.toml"]))
    shared = load_scenario(scenario([None, None, None]))
    a = simulate(load_fleet(same)[0], same)
    b = simulate(load_fleet(shared)[0], shared)
    np.testing.assert_array_equal(a.capture_time, b.capture_time)


def test_scenario_without_shared_problem(fleet_files, tmp_path):
    _, scenario = fleet_files
    sc = load_scenario(scenario(["base.toml", "base.toml"], shared=None))
    assert sc.problems == (tmp_path / "base.toml",) * 2
    from occtoolbox import ProblemFileError

    with pytest.raises(ProblemFileError, match=r"vehicle\[1\] names no problem"):
        load_scenario(scenario(["base.toml", None], shared=None))
    with pytest.raises(ProblemFileError, match=r"key 'vehicle\[0\].problem'.*does not exist"):
        load_scenario(scenario(["nope.toml"]))


CONTROL = "lo = -0.05\nhi = 0.05\nn = 3"


@pytest.mark.parametrize(("old", "new", "what"), [
    ("v_A = 1.0", "v_A = 1.2", "speed"),
    (CONTROL, CONTROL.replace("0.05", "0.1"), "control set"),
    (CONTROL, CONTROL.replace("n = 3", "n = 5"), "control set"),
])
def test_mismatched_pursuer_refused_naming_both_files(fleet_files, tmp_path, old, new, what):
    variant, scenario = fleet_files
    assert old in (tmp_path / "base.toml").read_text()
    other = variant("other", old, new)
    sc = load_scenario(scenario([None, "other.toml"]))
    with pytest.raises(ArgumentError) as info:
        load_fleet(sc)
    msg = str(info.value)
    assert what in msg and str(tmp_path / "base.toml") in msg and str(other) in msg, msg
    # the CLI prints the same as one line and solves nothing
    run = subprocess.run([sys.executable, "-m", "occtoolbox", "simulate", str(sc.source)],
                         capture_output=True, text=True, cwd=tmp_path,
                         env={"OCCTOOLBOX_CACHE": str(tmp_path / "cache"), "PATH": ""})
    assert run.returncode != 0 and not (tmp_path / "cache").exists()
    err = run.stderr.strip().splitlines()
    assert len(err) == 1 and what in err[0] and "other.toml" in err[0], run.stderr


def test_shipped_mixed_fleet_combines(problems_dir):
    """The shipped mixed fleet: five vehicles of three kinds, each kind its own problem file, all
    sharing the pursuer's v_A and control set (checked without solving)."""
    from occtoolbox import load_problem
    from occtoolbox.intercept import check_fleet

    sc = load_scenario(problems_dir / "mixed_fleet_scenario.toml")
    assert len(sc.vehicles) == 5
    problems = {p: load_problem(p) for p in sc.problems}
    kinds = {(float(q.sde.params["v_G"]), float(q.sde.params["sigma"])) for q in problems.values()}
    assert {v for v, _ in kinds} == {0.3, 0.5, 0.7} and len(kinds) == 3
    check_fleet(list(problems.values()))


@pytest.mark.parametrize(("value", "says"), [(3, "expected the problem file's path"),
                                              ("", "expected the problem file's path"),
                                              ("nope.toml", "does not exist")])
def test_bad_vehicle_problem_is_refused_by_key(fleet_files, value, says):
    from occtoolbox import ProblemFileError

    _, scenario = fleet_files
    path = scenario(["base.toml"])
    text = path.read_text().replace('problem = "base.toml"\n[simulation]',
                                    f"problem = {value!r}\n[simulation]".replace("'", '"'))
    path.write_text(text)
    with pytest.raises(ProblemFileError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert "key 'vehicle[0].problem'" in msg and says in msg and str(path) in msg, msg


@pytest.mark.parametrize("lookup", ["nearest", "linear"])
def test_mixed_fleet_compiled_loop_equals_python_loop(small_intercept_controller, other_controller,
                                                      problems_dir, lookup):
    """Two grids, two speeds, two noise levels in one fleet: the compiled loop and the step-by-step
    loop (the supervisor as any object) agree bit for bit."""
    from test_intercept import StepwiseSupervisor, assert_same_simulation

    scenario = load_scenario(problems_dir / "five_vehicle_scenario.toml")
    fleet = [small_intercept_controller, other_controller] * 2 + [small_intercept_controller]
    options = SimulationOptions(runs=120, seed=8, max_time=2000, lookup=lookup, record_run=3)
    a = simulate(fleet, scenario, options)
    b = simulate(fleet, scenario, options, supervisor=StepwiseSupervisor(scenario.p))
    assert_same_simulation(a, b)
    assert (a.switches > 0).any() and a.captured.sum() > 60


@pytest.mark.parametrize("lookup", ["nearest", "linear"])
def test_compiled_observation_reads_controls_off_the_target_faces(small_intercept_controller,
                                                                  lookup):
    """Next to the target box, where the lookups read the policy off its faces
    (``SegmentProblem.policy_read_states``), the compiled turn rate still equals the controller's
    own lookup, and U is read where the state is."""
    c = small_intercept_controller
    problem, grid = c.problem, c.grid
    rng = np.random.default_rng(5)
    runs = 600
    bounds = {name: (lo, hi) for name, lo, hi in problem.target.bounds}
    rel = np.array([rng.uniform(bounds[a.name][0] - 1.5 * a.step, bounds[a.name][1] + 1.5 * a.step,
                                runs) for a in grid.axes])
    rel[0] = np.maximum(rel[0], grid.axes[0].lo + 0.1)  # r > 0: a pose has a distance
    # poses with the pursuer at the origin heading along +x: the vehicle at (r, phi), heading alpha
    px, py, pth = np.zeros(runs), np.zeros(runs), np.zeros(runs)
    gx, gy = (rel[0] * np.cos(rel[1]))[:, None], (rel[0] * np.sin(rel[1]))[:, None]
    gth = rel[2][:, None]
    fleet = Fleet.from_controllers([c])
    U, u, accel = np.zeros((runs, 1)), np.zeros((runs, 1)), np.zeros((runs, 1))
    inside = np.zeros((runs, 1), dtype=bool)
    observe(px, py, pth, np.full(runs, fleet.v_a), gx, gy, gth, np.zeros((runs, 1)),
            *fleet.tables, lookup == "linear", np.ones(runs, dtype=bool), U, u, accel, inside)
    x = relative_state(px, py, pth, gx, gy, gth)[:, :, 0]
    moved = np.any(problem.policy_read_states(x, lookup) != x, axis=0)
    assert moved.sum() > 50 and (~inside[:, 0]).sum() > 50  # the rule is exercised
    np.testing.assert_allclose(u[:, 0], c.control(x, lookup), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(U[:, 0], c.expected_time(x, lookup), rtol=1e-12, atol=1e-9)


def _flown_by(controller, lookup: str):
    """``controller`` with its U said to be for ``lookup`` (``[solver] lookup``)."""
    problem = controller.problem
    return replace(controller, problem=problem.with_(settings=replace(problem.settings,
                                                                      lookup=lookup)))


def test_a_simulation_flies_the_controllers_own_lookup_unless_told(small_intercept_controller,
                                                                   problems_dir):
    """With no ``[simulation] lookup`` the segments are flown by the lookup their U is for: the
    same runs as that lookup named, bit for bit, for either lookup. Controllers of both lookups
    then cannot be flown as their U assume, and the simulation refuses, naming the key; a lookup
    named by hand against the controllers' is flown, with a warning."""
    from occtoolbox import AccuracyWarning

    scenario = load_scenario(problems_dir / "five_vehicle_scenario.toml")
    options = SimulationOptions(runs=60, seed=3, max_time=2000)
    captures = {}
    for lookup in ("nearest", "linear"):
        controller = _flown_by(small_intercept_controller, lookup)
        own = simulate(controller, scenario, options)
        named = simulate(controller, scenario, replace(options, lookup=lookup))
        assert own.lookup == named.lookup == lookup == own.summary()["lookup"]
        np.testing.assert_array_equal(own.capture_time, named.capture_time)
        captures[lookup] = own.capture_time
    assert not np.array_equal(captures["nearest"], captures["linear"])
    linear = _flown_by(small_intercept_controller, "linear")
    both = [small_intercept_controller, linear] * 2 + [linear]
    with pytest.raises(ArgumentError, match=r"linear and nearest lookup.*\[simulation\] lookup"):
        simulate(both, scenario, options)
    with pytest.warns(AccuracyWarning, match="their U is the expected time flown by linear"):
        result = simulate(linear, scenario, replace(options, lookup="nearest"))
    np.testing.assert_array_equal(result.capture_time, captures["nearest"])
