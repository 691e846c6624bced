"""Problem files: the shipped ones parse to the pinned conventions; every error names file and key."""

from __future__ import annotations

import math

import numpy as np
import pytest

from occtoolbox import DynamicsError, ProblemFileError, build_chain, load_problem
from occtoolbox.definition.expressions import ExpressionError, parse
from occtoolbox.definition.problem_file import read_toml

BASE = """
name = "t"
[parameters]
a = 1.0
b = "2*a"
[[axis]]
name = "x"
lo = 0.0
hi = 1.0
n = 11
[[axis]]
name = "th"
lo = -180
hi = 180
step = 30
periodic = true
units = "deg"
[[control]]
name = "u"
lo = -1
hi = 1
n = 3
[drift]
x = "a + u"
th = "0"
[diffusion]
x = "b"
[target]
x = [0.9, 1.0]
[[avoid]]
x = { le = 0.05 }
"""


def write(tmp_path, text):
    f = tmp_path / "p.toml"
    f.write_text(text)
    return f


def test_paper_problem_conventions(problems_dir):
    p = load_problem(problems_dir / "multi_vehicle_intercept.toml")
    r, phi, alpha = p.grid.axes
    assert p.grid.shape == (100, 72, 72)
    np.testing.assert_allclose(r.points, 5 + np.arange(100) * 199 / 99)
    np.testing.assert_allclose(phi.points, -np.pi + np.arange(72) * np.radians(5))
    assert phi.periodic and alpha.periodic and not r.periodic
    np.testing.assert_allclose(p.controls.values[:, 0], [-0.05, 0.0, 0.05])
    assert p.sde.params["sigma"] == pytest.approx(np.radians(10))
    assert p.costs.penalty == 1000
    # closed boxes: grid points at exactly +-10 deg and +-20 deg are inside
    coords = p.coordinates
    inside = p.target_mask
    # r in {5, 7.01, 9.02, 11.03, 13.04} (15.05 > 15): 5 points; phi: 5 points; alpha: 9 points
    assert inside.sum() == 5 * 5 * 9
    assert np.isclose(np.abs(coords[1, inside]).max(), np.radians(10))
    assert np.isclose(np.abs(coords[2, inside]).max(), np.radians(20))
    # avoid: r <= 5 outside the target
    assert (p.avoid_mask == ((coords[0] <= 5 + 1e-9) & ~inside)).all()


def test_base_file_parses(tmp_path):
    p = load_problem(write(tmp_path, BASE))
    assert p.sde.params["b"] == 2.0
    assert p.grid.axes[1].n == 12


def test_a_parameter_may_use_one_defined_after_it(tmp_path):
    """A controller file stores its problem with sorted keys, so a parameter can come back before
    the one it uses (sigma_omega = "sigma/tau" before tau): that order loads the same problem."""
    p = load_problem(write(tmp_path, BASE.replace("a = 1.0", "c = \"b + a\"\na = 1.0")))
    assert p.sde.params["c"] == 3.0 and list(p.sde.params)[:2] == ["c", "a"]


@pytest.mark.parametrize(
    ("change", "key", "fix"),
    [
        (("x = \"a + u\"", "x = \"a + q\""), "drift.x", "unknown name 'q'"),
        (("x = \"a + u\"", "x = \"a + (u\""), "drift.x", "bad syntax"),
        (("x = \"a + u\"", "x = \"__import__('os')\""), "drift.x", "not allowed"),
        (("[target]\nx = [0.9, 1.0]", ""), "target", "missing section"),
        (("[drift]", "[drifts]"), "drifts", "unknown key"),
        (("x = [0.9, 1.0]", "x = [1.0, 0.9]"), "target.x", "empty interval"),
        (("lo = 0.0\nhi = 1.0\nn = 11", "lo = 1.0\nhi = 0.0\nn = 11"), "axis[0]", "inverted"),
        (("lo = -180\nhi = 180\nstep = 30", "lo = -180\nhi = 170\nstep = 10"), "axis[1]", "full turn"),
        (("lo = -180\nhi = 180\nstep = 30", "lo = -180\nhi = 180\nstep = 25"), "axis[1]",
         "whole number of steps"),
        (("x = \"b\"", "x = \"-b\""), "diffusion.x", "negative"),
        (("x = { le = 0.05 }", "x = { below = 0.05 }"), "avoid[0].x", "le = value"),
        (("[target]\nx = [0.9, 1.0]", "[target]\nx = [0.93, 0.97]"), "target", "no grid point"),
        (("lo = -1\nhi = 1\nn = 3", "lo = 1\nhi = -1\nn = 3"), "control[0]", "inverted"),
        (("b = \"2*a\"", "b = \"2*zz\""), "parameters.b", "unknown name 'zz'"),
        (("a = 1.0", "a = \"b/2\""), "parameters.a", "['a', 'b'] are defined by each other"),
        (("[target]\nx = [0.9, 1.0]", "[target]\ny = [0.9, 1.0]"), "target.y", "not an axis"),
        (("[target]\nx = [0.9, 1.0]", "[target]"), "target", "empty box"),
        (("[target]", "[scheme]\nprecision = \"half\"\n[target]"), "scheme.precision",
         "must be one of ['double', 'single']"),
        (("[target]", "[scheme]\nprecision = 32\n[target]"), "scheme.precision", "got 32"),
    ],
)
def test_every_file_error_names_file_key_and_fix(tmp_path, change, key, fix):
    old, new = change
    assert old in BASE
    f = write(tmp_path, BASE.replace(old, new, 1))
    with pytest.raises(ProblemFileError) as info:
        load_problem(f)
    text = str(info.value)
    assert str(f) in text and f"key '{key}" in text and fix in text, text


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ProblemFileError, match="file not found"):
        load_problem(tmp_path / "nope.toml")
    f = write(tmp_path, "name = [unclosed")
    with pytest.raises(ProblemFileError, match="invalid TOML"):
        load_problem(f)


def test_expression_language_whitelist():
    e = parse("atan2(y, x) + max(abs(-x), 1) * pi ** 2", {"x", "y"})
    assert e.names == {"x", "y"}
    assert e.evaluate({"x": 1.0, "y": 0.0}) == pytest.approx(math.pi**2)
    for bad in ("x.real", "x if y else 1", "[x]", "lambda: 1", "open('f')", "x[0]", "'s'",
                "x < y", "sin(x, y)"):
        with pytest.raises(ExpressionError):
            parse(bad, {"x", "y"})


def test_nan_in_user_dynamics_names_the_state(tmp_path):
    text = BASE.replace('x = "a + u"', 'x = "a + u + log(x - 0.5)"')
    problem = load_problem(write(tmp_path, text))
    with pytest.raises(DynamicsError, match=r"drift is nan at state x=0(\.0)?, th=-180 deg"):
        build_chain(problem)


def test_read_toml_roundtrip(problems_dir):
    assert read_toml(problems_dir / "brownian_exit_1d.toml")["name"] == "brownian_exit_1d"


_LEAVES = ["x", "y", "u", "w", "2.5", "pi", "0.5"]


def _expression(draw, depth: int = 0) -> str:
    from hypothesis import strategies as st

    if depth > 3 or draw(st.booleans()):
        return draw(st.sampled_from(_LEAVES))
    kind = draw(st.sampled_from(["+", "-", "*", "/", "**", "neg", "sin", "atan2", "max", "sqrt"]))
    a = _expression(draw, depth + 1)
    if kind == "neg":
        return f"-({a})"
    if kind in ("sin", "sqrt"):
        return f"{kind}({a})"
    b = _expression(draw, depth + 1)
    return f"{kind}({a}, {b})" if kind in ("atan2", "max") else f"({a}) {kind} ({b})"


def test_evaluation_reusing_control_free_parts_is_exact():
    """Expression.evaluate_reusing over several controls with one memo gives, for every generated
    expression, the arrays a fresh evaluate gives per control, bit for bit (NaN where they are)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    rng = np.random.default_rng(0)
    env = {"x": rng.uniform(-3, 3, 64), "y": rng.uniform(-3, 3, 64)}
    controls = [{"u": u, "w": w} for u in (-0.5, 0.0, 1.5) for w in (0.0, 2.0)]

    @settings(max_examples=150, deadline=None)
    @given(st.composite(lambda draw: _expression(draw))())
    def check(source):
        expr = parse(source, ["x", "y", "u", "w"])
        memo: dict = {}
        for control in controls:
            full = {**env, **control}
            want = np.broadcast_to(expr.evaluate(full), (64,))
            got = np.broadcast_to(expr.evaluate_reusing(full, frozenset(control), memo), (64,))
            np.testing.assert_array_equal(got, want)

    check()


# ---------------------------------------------------------------- extends
def test_the_fleet_kinds_are_the_accurate_file_with_two_parameters():
    """Each fleet kind resolves to the accurate intercept file with only its name, description, v_G
    and sigma changed: the same grid, chain, U recipe and lookup, so the fleet's kinds differ only
    in the ground vehicle, and each is solved as accurately as the others."""
    from occtoolbox.problems import path

    accurate = load_problem(path("multi_vehicle_intercept_accurate.toml"))
    kinds = {"intercept_fast_erratic": (0.7, "20*pi/180"), "intercept_slow_calm": (0.3, "5*pi/180")}
    for name, (speed, noise) in kinds.items():
        problem = load_problem(path(f"{name}.toml"))
        assert problem.name == name and "extends" not in problem.definition
        assert problem.hash != accurate.hash
        assert problem.grid == accurate.grid and problem.scheme == accurate.scheme
        assert problem.settings == accurate.settings and problem.settings.lookup == "linear"
        mine, base = dict(problem.definition), dict(accurate.definition)
        assert mine["parameters"] == {**base["parameters"], "v_G": speed, "sigma": noise}
        same = {k for k in base if k not in ("name", "description", "parameters")}
        assert {k: mine.get(k) for k in same} == {k: base[k] for k in same}


_BASE = """name = "base"
[parameters]
a = 1.0
b = 2.0
[[axis]]
name = "x"
lo = 0.0
hi = 1.0
n = 11
[[control]]
name = "u"
lo = -1.0
hi = 1.0
n = 3
[drift]
x = "a*u"
[diffusion]
x = "0.1*b"
[target]
x = [0.9, 1.0]
[solver]
tol = 1e-7
bk_tol = 1e-9
"""


def test_tables_merge_and_arrays_replace(tmp_path):
    (tmp_path / "base.toml").write_text(_BASE)
    child = tmp_path / "child.toml"
    child.write_text('extends = "base.toml"\n[parameters]\nb = 5.0\n[solver]\ntol = 1e-5\n'
                     '[[axis]]\nname = "x"\nlo = 0.0\nhi = 2.0\nn = 21\n')
    problem = load_problem(child)
    assert problem.name == "child"  # the name is the file's own, not inherited
    assert problem.sde.params == {"a": 1.0, "b": 5.0}
    assert problem.settings.tol == 1e-5 and problem.settings.bk_tol == 1e-9
    assert problem.grid.shape == (21,) and problem.grid.axes[0].hi == 2.0
    # a chain of three, each file relative to the one that names it
    (tmp_path / "sub").mkdir()
    grandchild = tmp_path / "sub" / "grandchild.toml"
    grandchild.write_text('extends = "../child.toml"\nname = "g"\n[parameters]\na = 3.0\n')
    assert load_problem(grandchild).sde.params == {"a": 3.0, "b": 5.0}


@pytest.mark.parametrize(("files", "says"), [
    ({"a.toml": 'extends = "a.toml"'}, "cycle"),
    ({"a.toml": 'extends = "b.toml"', "b.toml": 'extends = "a.toml"'}, "cycle"),
    ({"a.toml": 'extends = "missing.toml"'}, "missing.toml"),
    ({"a.toml": "extends = 3"}, "extends"),
])
def test_bad_extends_are_refused_by_name(tmp_path, files, says):
    for name, text in files.items():
        (tmp_path / name).write_text(text + "\n")
    with pytest.raises(ProblemFileError, match=says):
        load_problem(tmp_path / "a.toml")
