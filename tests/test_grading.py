"""Grids graded toward a point by a change of variables (occtoolbox.definition.grading)."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest

from occtoolbox import problem_from_dict, solve_segment
from occtoolbox.definition.grading import graded
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.errors import ArgumentError
from occtoolbox.problems import path

from reference_problems import brownian_exact, double_integrator_time, states_outside_box


def _solve(data):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return solve_segment(problem_from_dict(data))


def test_a_graded_noisy_axis_converges_to_the_closed_form_at_first_order():
    """dx = (mu + u) dt + dw on [0, 2], reflecting at 0, target x = 2, graded toward the target:
    the rewritten drift carries Ito's term -psi''(x)/2, as large as the drift itself near x = 2,
    so without it U would stay 0.8 off (measured); with it U converges to the closed form at first
    order in the nodes, like the uniform grid."""
    x = np.linspace(0.0, 1.95, 40)[None]
    errors = []
    for n in (41, 81):
        data = read_toml(path("brownian_exit_1d.toml"))
        data["axis"][0]["n"] = n
        rewritten, grading = graded(data, {"x": (2.0, 0.3)})
        controller, hjb, bk = _solve(rewritten)
        assert hjb.success and bk.success
        U = controller.expected_time(grading.to_grid(x), "linear")
        errors.append(float(np.max(np.abs(U - brownian_exact(x[0])))))
    order = np.log2(errors[0] / errors[1])
    assert 0.8 <= order <= 1.2, errors
    assert errors[1] <= 0.03, errors


def _double_integrator(n: int, width: float | None):
    data = read_toml(path("double_integrator_2d.toml"))
    data["parameters"]["sigma"] = 0.0
    data["axis"][0]["n"] = data["axis"][1]["n"] = n
    data["scheme"] = {"accuracy": "accurate", "courant": 3}
    if width is None:
        return data, None
    return graded(data, {"x": (0.0, width), "v": (0.0, width)})


def test_grading_toward_the_box_brings_the_double_integrator_closer_to_the_exact_time():
    """Without noise the double integrator's minimum time is Holder-1/2 at the box, and the error
    made there is paid from every state. Nodes crowded toward the box (width 0.1: cells 0.3 times
    the uniform ones there) put V within 2% of the closed form at far more of 200 seeded states at 401^2
    than the uniform grid with as many nodes (measured 70% against 36%, median errors 1.4% and
    2.4%); the controller's U agrees with V."""
    x = states_outside_box(0.8, 0.05, 200, seed=1)
    exact = double_integrator_time(x)
    within = {}
    for width in (None, 0.1):
        data, grading = _double_integrator(401, width)
        controller, hjb, bk = _solve(data)
        assert hjb.success and bk.success
        y = x if grading is None else grading.to_grid(x)
        V = controller.value(y, "linear")
        within[width] = float(np.mean(np.abs(V / exact - 1.0) <= 0.02))
        assert np.median(V / exact - 1.0) > 0  # from above, as the chain's diffusion delays
    assert within[0.1] >= 0.6 and within[0.1] >= within[None] + 0.2, within
    U = controller.expected_time(y, "linear")
    assert np.median(np.abs(U / V - 1.0)) <= 0.005


def test_grading_maps_states_and_sets_both_ways():
    data = read_toml(path("brownian_exit_1d.toml"))
    rewritten, grading = graded(data, {"x": (2.0, 0.3)})
    x = np.array([[0.0, 0.7, 2.0]])
    np.testing.assert_allclose(grading.to_state(grading.to_grid(x)), x, atol=1e-14)
    axis = rewritten["axis"][0]
    assert axis["lo"] == pytest.approx(np.arcsinh(-2.0 / 0.3)) and axis["hi"] == 0.0
    assert rewritten["target"]["x"] == [0.0, 0.0]
    assert data["axis"][0]["lo"] == 0.0  # the input is left as it was


@pytest.mark.parametrize("axes, match", [
    ({"y": (0.0, 1.0)}, "no axis named 'y'"),
    ({"x": (0.0, 0.0)}, "grade.width: must be > 0"),
    ({"x": (0.0,)}, "needs \\(centre, width\\)"),
    ({"x": ("a", 1.0)}, "grade.centre: must be a finite number"),
])
def test_bad_grading_names_the_axis(axes, match):
    with pytest.raises(ArgumentError, match=match):
        graded(read_toml(path("brownian_exit_1d.toml")), axes)


def test_periodic_axes_and_steps_are_refused():
    data = read_toml(path("multi_vehicle_intercept.toml"))
    with pytest.raises(ArgumentError, match="axis 'phi' is periodic or has units"):
        graded(data, {"phi": (0.0, 1.0)})
    data = read_toml(path("brownian_exit_1d.toml"))
    data["axis"][0] = {k: v for k, v in data["axis"][0].items() if k != "n"} | {"step": 0.05}
    with pytest.raises(ArgumentError, match="gives a step"):
        graded(data, {"x": (2.0, 0.3)})


def test_one_sided_avoid_sets_and_boxes_are_mapped_on_the_graded_axis():
    data = read_toml(path("multi_vehicle_intercept.toml"))
    rewritten, grading = graded(data, {"r": (5.0, 10.0)})
    assert rewritten["avoid"] == [{"r": {"le": 0.0}}]
    assert rewritten["target"]["r"] == pytest.approx([0.0, np.arcsinh(1.0)])
    assert rewritten["target"]["phi"] == data["target"]["phi"]  # other axes as they were
    problem = problem_from_dict(rewritten)
    x = np.array([[5.0, 60.0], [0.0, 0.5], [0.0, -1.0]])
    inside = problem.target.contains(problem.grid, grading.to_grid(x))
    assert inside.tolist() == [True, False]


GRADED_FILE = """
name = "graded_double_integrator"
[[axis]]
name = "x"
lo = -1.0
hi = 1.0
n = 101
grade = { centre = 0.0, width = 0.1 }
[[axis]]
name = "v"
lo = -1.0
hi = 1.0
n = 101
grade = { centre = 0.0, width = 0.1 }
[[control]]
name = "u"
lo = -1.0
hi = 1.0
n = 3
[drift]
x = "v"
v = "u"
[target]
x = [-0.05, 0.05]
v = [-0.05, 0.05]
[scheme]
accuracy = "accurate"
courant = 3
"""


def test_a_problem_file_grades_an_axis_and_its_states_stay_in_the_file_units(tmp_path, capsys):
    """``[[axis]] grade`` rewrites the file as graded() does; states given to the CLI, the plots
    and check stay in the file's units (x, not asinh(x / w)), and a saved controller reloads."""
    from occtoolbox import load_problem
    from occtoolbox.cli import main

    file = tmp_path / "graded.toml"
    file.write_text(GRADED_FILE)
    problem = load_problem(file)
    assert [a.grade for a in problem.grid.axes] == [(0.0, 0.1), (0.0, 0.1)]
    x = problem.grid.parse_state("x=0.5,v=0.2")
    np.testing.assert_allclose(x, np.arcsinh(np.array([0.5, 0.2]) / 0.1))
    # the same problem as the Python rewrite of the same contents
    data = read_toml(file)
    for axis in data["axis"]:
        del axis["grade"]
    rewritten, _ = graded(data, {"x": (0.0, 0.1), "v": (0.0, 0.1)})
    assert problem_from_dict(rewritten).grid.axes[0].points.tolist() == \
        problem.grid.axes[0].points.tolist()
    out = tmp_path / "c.npz"
    assert main(["solve", str(file), "--out", str(out), "--quiet", "--json"]) == 0
    capsys.readouterr()
    assert main(["query", str(out), "--state", "x=0.5,v=0.2", "--json"]) == 0
    V = json.loads(capsys.readouterr().out)["V"]
    exact = double_integrator_time(np.array([[0.5], [0.2]]))[0]
    assert abs(V / exact - 1.0) <= 0.05, (V, exact)
    assert main(["check", str(out), "--state", "x=0.5,v=0.2", "--runs", "2", "--json"]) == 0
    flown = json.loads(capsys.readouterr().out)["states"][0]
    assert flown["state"] == pytest.approx({"x": 0.5, "v": 0.2})
    # noise-free: the controller arrives within 1.05 U (issue 23's arrival rule; at 101^2 it
    # takes 1.55 against U = 1.60 and T* = 1.52)
    assert flown["reached"] == 1.0 and flown["timeouts"] == 0.0
    assert flown["mc_mean"] <= 1.05 * flown["U"]
    assert main(["export", str(out), "--format", "c", "--out", str(tmp_path / "c")]) == 2
    assert "graded" in capsys.readouterr().err


@pytest.mark.parametrize("grade, match", [
    ("{ centre = 0.0 }", "give both centre and width"),
    ("{ centre = 0.0, width = -1.0 }", "axis\\[0\\].grade.width"),
    ("{ centre = 0.0, width = 0.1, power = 2 }", "power"),
    ("0.1", "expected \\{ centre"),
])
def test_bad_grade_keys_name_the_key(tmp_path, grade, match):
    from occtoolbox import load_problem
    from occtoolbox.errors import ProblemFileError

    file = tmp_path / "bad.toml"
    file.write_text(GRADED_FILE.replace("grade = { centre = 0.0, width = 0.1 }", f"grade = {grade}",
                                        1))
    with pytest.raises(ProblemFileError, match=match):
        load_problem(file)


def test_a_graded_file_names_the_key_at_fault(tmp_path):
    """The rewrite runs before the loader's own checks, so its errors name the file's keys."""
    from occtoolbox import load_problem
    from occtoolbox.errors import ProblemFileError

    file = tmp_path / "bad.toml"
    file.write_text(GRADED_FILE.replace('x = "v"', 'x = "v + w"'))
    with pytest.raises(ProblemFileError, match=r"key 'drift\.x'.*unknown name 'w'"):
        load_problem(file)
    file.write_text(GRADED_FILE.replace("hi = 1.0\nn = 101", "hi = 1.0\nperiodic = true\nn = 101",
                                        1))
    with pytest.raises(ProblemFileError, match=r"key 'axis\[0\]\.grade'.*periodic"):
        load_problem(file)


def test_the_graded_intercept_file_puts_the_collision_face_inside_its_grid():
    """The shipped graded file: r runs below the collision face r = 5 with cells of about 0.2 there,
    so the avoid set r <= 5 holds grid states and flown paths below the face stay on the grid."""
    from occtoolbox import load_problem

    problem = load_problem(path("multi_vehicle_intercept_graded.toml"))
    r = problem.grid.axes[0]
    assert r.grade == (5.0, 5.0)
    nodes = r.to_display(r.points)
    assert nodes[0] == pytest.approx(0.5) and nodes[-1] == pytest.approx(204.0)
    assert np.diff(nodes)[np.searchsorted(nodes, 5.0)] < 0.25
    assert problem.avoid_mask.sum() > 0 and problem.target_mask.sum() > 0
    assert (nodes < 5.0 - 1e-9).sum() >= 15


@pytest.mark.slow
def test_near_the_target_the_graded_intercept_reads_as_the_closed_loop():
    """The 20 near-target states of the accurate file's benchmark (within 3 of its cells of the
    target, seed 23), flown 4000 times at dt 0.05: the graded file's U is within max(5%, CI95) at
    15 of them, where the accurate file's, whose chains hold a path on the face r = 5, is at 8
    (docs/validation.md, "Near the target"). About a minute on 2 cores (measured 66 s)."""
    from occtoolbox import load_problem
    from occtoolbox.definition.sets import cells_outside
    from occtoolbox.verification.closed_loop import closed_loop

    accurate = load_problem(path("multi_vehicle_intercept_accurate.toml"))
    free = ~(accurate.target_mask | accurate.avoid_mask)
    cells = cells_outside(accurate.target, accurate.grid, accurate.coordinates)
    near = np.flatnonzero(free & (cells <= 3 + 1e-9))
    x = accurate.coordinates[:, np.sort(np.random.default_rng(23).choice(near, 20, replace=False))]
    problem = load_problem(path("multi_vehicle_intercept_graded.toml"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        controller, hjb, bk = solve_segment(problem)
    assert hjb.success and bk.success
    y = x.copy()
    y[0] = problem.grid.axes[0].from_display(x[0])
    result = closed_loop(controller, y, runs=4000, dt=0.05, seed=23)
    within = sum(s.within_of(0.05) for s in result.states)
    print(f"graded intercept near the target ({result.lookup} lookup): {within} of 20 within 5%, "
          f"mean bias {100 * result.mean_bias[0]:+.2f}% +- {100 * result.mean_bias[1]:.2f}%")
    assert within >= 14, [(s.U, s.mc_mean) for s in result.states]


def test_a_graded_boat_flown_with_linear_lookup_arrives_from_every_state():
    """The boat in a current (no noise) on a 201² grid graded toward its box (width 1), flown with
    linear lookup of the heading from the 40 seeded random states of the shipped file's grid. Seven
    of them never arrived while a heading was interpolated by turning from the first corner's value
    (135 and -135 degrees at the box's corner gave 0, away from it); as the direction of the
    corners' unit vectors, every path arrives within 1.05 U plus one cell's crossing (0.09 / 0.5)."""
    from types import SimpleNamespace

    from occtoolbox import load_problem, problem_from_dict
    from occtoolbox.definition.problem_file import read_toml
    from occtoolbox.verification.closed_loop import closed_loop, sample_states

    shipped = load_problem(path("boat_current_2d.toml"))
    data = read_toml(path("boat_current_2d.toml"))
    for axis in data["axis"]:
        axis.update(n=201, grade={"centre": 0.0, "width": 1.0})
    problem = problem_from_dict(data, "graded boat")
    controller, hjb, bk = solve_segment(problem)
    assert hjb.success and bk.success
    x = np.hstack([sample_states(SimpleNamespace(problem=shipped), 20, seed) for seed in (1, 2)])
    y = np.stack([problem.grid.axes[d].from_display(x[d]) for d in range(2)])
    result = closed_loop(controller, y, runs=2, dt=0.0005, lookup="linear")
    for s in result.states:
        assert s.reached == 1.0, s
        assert s.mc_mean <= 1.05 * s.U + 0.09 / 0.5, s


@pytest.mark.slow
def test_the_accurate_double_integrator_reads_as_the_closed_loop():
    """The graded 301² double integrator, flown 4000 times at dt 0.0005 from the 20 states within 3
    cells of the box and 20 random states of the 41² file's grid (the benchmark's states, seed 23 and
    seed 1): U within max(5%, CI95) of the flight at 18 or more near the box, within max(2%, CI95)
    at 19 or more at random (docs/validation.md, "Every shipped problem": 20 and 20 measured). About
    two minutes on 2 cores."""
    from types import SimpleNamespace

    from occtoolbox import load_problem
    from occtoolbox.definition.sets import cells_outside
    from occtoolbox.verification.closed_loop import closed_loop, sample_states

    reference = load_problem(path("double_integrator_2d.toml"))
    free = ~(reference.target_mask | reference.avoid_mask)
    cells = cells_outside(reference.target, reference.grid, reference.coordinates)
    near = np.flatnonzero(free & (cells <= 3 + 1e-9))
    problem = load_problem(path("double_integrator_2d_accurate.toml"))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        controller, hjb, bk = solve_segment(problem)
    assert hjb.success and bk.success
    sets = {"near": (reference.coordinates[:, np.sort(np.random.default_rng(23).choice(near, 20,
                                                                                       replace=False))],
                     0.05, 18),
            "random": (sample_states(SimpleNamespace(problem=reference), 20, 1), 0.02, 19)}
    for name, (x, tol, need) in sets.items():
        y = np.stack([problem.grid.axes[d].from_display(x[d]) for d in range(2)])
        result = closed_loop(controller, y, runs=4000, dt=0.0005, seed=23)
        within = sum(s.within_of(tol) for s in result.states)
        print(f"accurate double integrator, {name} ({result.lookup} lookup): {within} of 20 "
              f"within, mean bias {100 * result.mean_bias[0]:+.2f}% +- "
              f"{100 * result.mean_bias[1]:.2f}%")
        assert within >= need, (name, [(s.U, s.mc_mean) for s in result.states])


@pytest.mark.parametrize("kwargs, match", [
    ({"grade": (0.0, -1.0)}, "grade width must be positive"),
    ({"grade": (0.0,)}, "grade is \\(centre, width\\)"),
    ({"grade": (0.0, 1.0), "periodic": True}, "only a bounded axis without units"),
])
def test_a_graded_axis_refuses_a_bad_grade(kwargs, match):
    from occtoolbox.definition.grid import Axis

    with pytest.raises(ArgumentError, match=match):
        Axis("x", -1.0, 1.0, 5, **kwargs)
    axis = Axis("x", -1.0, 1.0, 5, grade=(0.5, 0.2))
    np.testing.assert_allclose(axis.to_display(axis.from_display([-1.0, 0.5, 1.0])), [-1.0, 0.5, 1.0])
