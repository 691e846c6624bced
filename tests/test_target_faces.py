"""No controller stalls at its target: lookups outside the target box read controls a solver chose.

The HJB and Kolmogorov solvers leave a placeholder control at target nodes (the target absorbs, so
no equation reads it), but a lookup at a state up to half a cell outside a face reads the face
node. Before the face rule, a noise-free boat in a current was pushed back out at the face by the
placeholder and chattered there until the time limit, from every start. These tests fly
deterministic closed loops in 1-D, 2-D and 3-D, with both lookups and both schemes, and hold the
flown time to the controller's own U: reached from every sampled state, within 1.05 U plus one
cell's crossing time.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from occtoolbox import problem_from_dict, solve_segment
from occtoolbox.definition.sets import cells_outside, face_sources
from occtoolbox.verification.closed_loop import closed_loop, sample_states


def _line() -> dict:
    """1-D: dx = u dt with u in {-1, 0, 1}; the placeholder (u = -1) pushes out at x = -0.5."""
    return {"name": "line", "axis": [{"name": "x", "lo": -2.0, "hi": 2.0, "n": 41}],
            "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}],
            "drift": {"x": "u"}, "target": {"x": [-0.5, 0.5]},
            "costs": {"running": 1, "penalty": 0}}


def _boat() -> dict:
    """2-D: unit speed, 16 headings, a current of 0.5 along +x; the placeholder heads along -x."""
    return {"name": "boat", "parameters": {"c": 0.5},
            "axis": [{"name": "x", "lo": -3.0, "hi": 3.0, "n": 61},
                     {"name": "y", "lo": -3.0, "hi": 3.0, "n": 61}],
            "control": [{"name": "theta", "lo": -math.pi, "hi": math.pi - 2 * math.pi / 16,
                         "n": 16}],
            "drift": {"x": "cos(theta) + c", "y": "sin(theta)"},
            "target": {"x": [-0.5, 0.5], "y": [-0.5, 0.5]},
            "costs": {"running": 1, "penalty": 0}}


def _dubins() -> dict:
    """3-D: a Dubins car (speed 1, turn rate in {-0.5, 0, 0.5}) to a box in the plane."""
    return {"name": "dubins_box",
            "axis": [{"name": "x", "lo": -8.0, "hi": 8.0, "n": 65},
                     {"name": "y", "lo": -8.0, "hi": 8.0, "n": 65},
                     {"name": "theta", "lo": -180, "hi": 180, "step": 10, "periodic": True,
                      "units": "deg"}],
            "control": [{"name": "w", "lo": -0.5, "hi": 0.5, "n": 3}],
            "drift": {"x": "cos(theta)", "y": "sin(theta)", "theta": "w"},
            "target": {"x": [-1.0, 1.0], "y": [-1.0, 1.0]},
            "costs": {"running": 1, "penalty": 0}}


#: (definition, the slowest speed toward the box, how far from the grid's edges the starts lie):
#: the Dubins car starts two turning diameters inside, so that no flown path leaves the grid (beyond
#: an open edge the chain reflects, which is the open-edge margin's business, not this test's)
CASES = {"1-D line": (_line, 1.0, 0.0), "2-D boat": (_boat, 0.5, 0.0),
         "3-D Dubins": (_dubins, 1.0, 4.0)}


@functools.cache  # one solve per problem and scheme for the whole module: controllers are frozen
def _solve(make, scheme):
    definition = make()
    definition["scheme"] = {"name": scheme}  # named: the library's defaults, not a preset
    controller, hjb, bk = solve_segment(problem_from_dict(definition))
    assert hjb.success and bk.success
    return controller


#: The upwind chain's numerical diffusion lets it leak into the Dubins box from a circle that the
#: flown car never leaves: from (-1.5, 0, 90 deg) the car turns at -0.5 around a circle of radius
#: 2 that encloses the box, forever, while the chain's U is 6.0. That is the upwind chain's
#: noise-free bias, not a face's placeholder; the semi-Lagrangian chain arrives.
UPWIND_CIRCLES = pytest.mark.xfail(strict=True, reason="upwind U of a noise-free Dubins car is not "
                                   "its flown time: it can circle the box")


@pytest.mark.parametrize(("case", "scheme"), [
    ("1-D line", "upwind"), ("1-D line", "semi-lagrangian"),
    ("2-D boat", "upwind"), ("2-D boat", "semi-lagrangian"),
    pytest.param("3-D Dubins", "upwind", marks=UPWIND_CIRCLES), ("3-D Dubins", "semi-lagrangian")])
def test_noise_free_loop_arrives_within_its_u(case, scheme):
    """From 20 seeded free states, with either lookup, every flown path reaches the target, and it
    takes at most 1.05 U plus the time to cross one cell at the slowest speed toward the box."""
    make, speed, inset = CASES[case]
    controller = _solve(make, scheme)
    grid = controller.grid
    cell = float(max(a.step for a in grid.axes if not a.periodic)) / speed
    problem = controller.problem
    free = int((~(problem.target_mask | problem.avoid_mask)).sum())
    states = sample_states(controller, min(2000, free), seed_=7)
    inner = np.ones(states.shape[1], dtype=bool)
    for d, axis in enumerate(grid.axes):
        if not axis.periodic:
            inner &= (states[d] >= axis.lo + inset) & (states[d] <= axis.hi - inset)
    states = states[:, np.flatnonzero(inner)[:: max(1, int(inner.sum()) // 20)][:20]]
    for lookup in ("nearest", "linear"):
        if lookup == "linear" and case != "1-D line":
            continue  # a heading cannot be interpolated across its seam; the line's control can
        result = closed_loop(controller, states, runs=2, dt=0.01, lookup=lookup, seed=1)
        for s in result.states:
            assert s.reached == 1.0 and s.timeouts == 0.0, (case, scheme, lookup, s.state)
            assert s.mc_mean <= 1.05 * s.U + cell, (case, scheme, lookup, s.state, s.mc_mean, s.U)


def test_starts_half_a_cell_outside_each_face_arrive():
    """The boat started just outside each face and corner of its box (the states whose nearest
    node is a face node, so U reads 0 there) reaches it within one cell's crossing time at the
    slowest speed toward the box (0.5, against the current)."""
    controller = _solve(_boat, "upwind")
    h = controller.grid.steps[0]
    offsets = [(-1, 0), (1, 0), (0, -1), (0, 1), (1, 1), (-1, -1), (1, -1), (-1, 1)]
    beyond = 0.5 + 0.4 * h  # nearest node: the face node at 0.5

    def coordinate(side):
        return side * beyond if side else 0.2

    starts = np.array([[coordinate(sx), coordinate(sy)] for sx, sy in offsets]).T
    result = closed_loop(controller, starts, runs=2, dt=0.002, seed=1)
    for s in result.states:
        assert s.reached == 1.0, s.state
        assert s.mc_mean <= 1.05 * s.U + h / 0.5, (s.state, s.mc_mean, s.U)


def test_outside_lookups_never_read_a_placeholder():
    """At 5,000 seeded states within 1.5 cells outside the boat's box, the nearest lookup's control
    is the policy of a node outside the box or of a face node that holds one (never the solvers'
    placeholder); face sources lie outside the box."""
    controller = _solve(_boat, "upwind")
    problem = controller.problem
    grid = problem.grid
    faces, sources = face_sources(grid, problem.target_mask)
    assert faces.size and not problem.target_mask[sources].any()
    assert np.array_equal(controller.policy_grid[faces], controller.policy_grid[sources])
    rng = np.random.default_rng(11)
    h = grid.steps[0]
    x = rng.uniform(-0.5 - 1.5 * h, 0.5 + 1.5 * h, size=(2, 20_000))
    outside = ~problem.target.contains(grid, x)
    x = x[:, outside][:, :5000]
    node = grid.nearest_index(x)
    reads_target = problem.target_mask[node]
    assert reads_target.any()  # the case that used to stall is exercised
    assert np.isin(node[reads_target], faces).all()


def test_face_sources_of_a_periodic_box():
    """On a periodic axis the box's faces wrap: a box across the seam has sources on both sides,
    and a box touching a bounded edge has no face (and no source) beyond that edge."""
    from occtoolbox.definition.grid import Axis, Grid

    grid = Grid((Axis("a", 0.0, 1.0, 10, periodic=True), Axis("b", 0.0, 1.0, 5)))
    inside = np.zeros(grid.shape, dtype=bool)
    inside[[9, 0, 1], 0:2] = True  # across the seam, touching b's lower edge
    faces, sources = face_sources(grid, inside.ravel())
    k = np.stack(np.unravel_index(faces, grid.shape))
    s = np.stack(np.unravel_index(sources, grid.shape))
    assert not inside.ravel()[sources].any()
    assert set(map(tuple, k.T)) == {(9, 0), (1, 0), (9, 1), (0, 1), (1, 1)}  # not (0, 0)
    # a = 9 steps down across the box's lower face (a = 0 above it is inside, across the seam);
    # b = 0 lies on the grid's edge, so it steps up only where b + 1 is outside
    by_face = {tuple(a): tuple(b) for a, b in zip(k.T, s.T, strict=True)}
    assert by_face[(9, 0)] == (8, 0)
    assert by_face[(1, 1)] == (2, 2)
    assert by_face[(0, 1)] == (0, 2)



def _near_box_outside(problem, count: int, seed: int, cells: float = 1.5) -> np.ndarray:
    """Seeded states outside the target box but within ``cells`` cells of it on every box axis."""
    grid = problem.grid
    rng = np.random.default_rng(seed)
    bounds = {name: (lo, hi) for name, lo, hi in problem.target.bounds}
    columns = []
    for axis in grid.axes:
        lo, hi = bounds.get(axis.name, (axis.lo, axis.hi))
        reach = cells * axis.step if axis.name in bounds else 0.0
        columns.append(rng.uniform(lo - reach, hi + reach, 4 * count))
    x = np.array(columns)
    return x[:, ~problem.target.contains(grid, x)][:, :count]


@pytest.mark.parametrize("case", ["2-D boat", "3-D Dubins"])
def test_lookups_outside_read_only_nodes_outside(case):
    """At 5,000 seeded states within 1.5 cells outside the box, the nearest node and every
    multilinear corner of non-zero weight at which the policy is read lie outside the box; the
    states that read it elsewhere are exactly those less than a node outside a face."""
    controller = _solve(CASES[case][0], "semi-lagrangian")
    problem = controller.problem
    grid = problem.grid
    x = _near_box_outside(problem, 5000, seed=3)
    read = problem.policy_read_states(x)
    assert not problem.target_mask[grid.nearest_index(read)].any()
    index, weight = grid.corner_weights(problem.policy_read_states(x, "linear"))
    assert not (problem.target_mask[index] & (weight > 1e-12)).any()
    moved = np.any(read != x, axis=0)
    # moved exactly where the plain nearest lookup reads a target node
    assert np.array_equal(moved, problem.target_mask[grid.nearest_index(x)])
    # the plain lookups read target nodes at some of these states: the rule is exercised
    assert problem.target_mask[grid.nearest_index(x)].any() and moved.any() and not moved.all()
    # a state is moved only by less than a cell per axis, and only away from the box
    assert (np.abs(read - x) < grid.steps[:, None]).all()
    assert (cells_outside(problem.target, grid, read) >= cells_outside(problem.target, grid, x)).all()
    # far from the box nothing moves
    far = np.array([[-2.0, 2.0, 0.3], [0.0, -2.5, 2.0]])
    far = np.vstack([far, np.zeros((grid.ndim - 2, 3))])
    np.testing.assert_array_equal(problem.policy_read_states(far), far)


def test_off_faces_on_a_periodic_box_across_the_seam():
    """A box across a periodic axis's seam: a state between a face and the last node outside it
    moves onto that node, on either side and a whole turn away; others stay."""
    from occtoolbox.core.table_kernels import off_faces_all
    from occtoolbox.definition.grid import Axis, Grid
    from occtoolbox.definition.sets import Box, face_band

    grid = Grid((Axis("a", 0.0, 1.0, 10, periodic=True), Axis("b", 0.0, 1.0, 11)))
    band = face_band(grid, Box.of(a=(-0.15, 0.15), b=(0.3, 0.7)))
    x = np.array([[0.83, 0.17, 1.17, -0.83, 0.5, 0.83, 0.0, 0.83, 0.0, 0.0],
                  [0.5, 0.5, 0.5, 0.5, 0.5, 0.25, 0.75, 0.1, 0.27, 0.22]])
    out = np.empty_like(x)
    # linear: a cell that straddles a face has a corner in the box
    off_faces_all(x, band, True, out)
    want = np.array([[0.8, 0.2, 1.2, -0.8, 0.5, 0.8, 0.0, 0.83, 0.0, 0.0],
                     [0.5, 0.5, 0.5, 0.5, 0.5, 0.2, 0.8, 0.1, 0.2, 0.2]])
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-12)
    # nearest: a's faces lie half-way between nodes, so no nearest node outside is in the box;
    # b = 0.27 is nearest to the face node 0.3 and moves to 0.2, b = 0.22 is nearest to 0.2
    off_faces_all(x, band, False, out)
    want[:, :8] = x[:, :8]
    want[1, 6], want[1, 9] = 0.8, 0.22  # (0, 0.75): a tie, read as the face node would be
    np.testing.assert_allclose(out, want, rtol=0, atol=1e-12)
    assert np.array_equal(face_band(grid, None)[2:],
                          np.array([[-np.inf] * 2] * 3 + [[np.inf] * 2] * 3))


@pytest.mark.parametrize("k", [1, 2, 3])
def test_beside_a_corner_the_boat_flies_along_the_face_line(k):
    """From the nodes ``k`` cells out on the lines of the box's faces y = +-0.5, beside its corners,
    the straight path along the line meets the corner: T* = k h / 1.5 downstream of the box and
    k h / 0.5 upstream (heading 0 or pi, in the control set). The noise-free flight arrives within
    one time step of T*. Before the lookups read the table off the faces, the corner node's
    control (its diagonal neighbour's) turned the boat in the last half cell: 12.5% late at k = 1.
    """
    controller = _solve(_boat, "semi-lagrangian")
    h = controller.grid.steps[0]
    starts, exact = [], []
    for y in (-0.5, 0.5):
        starts += [(-0.5 - k * h, y), (0.5 + k * h, y)]
        exact += [k * h / 1.5, k * h / 0.5]
    dt = 0.0005
    result = closed_loop(controller, np.array(starts).T, runs=2, dt=dt, seed=1)
    for s, t_star in zip(result.states, exact, strict=True):
        assert s.reached == 1.0, s.state
        assert t_star - 1e-12 <= s.mc_mean <= t_star + dt + 1e-12, (s.state, s.mc_mean, t_star)


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_no_read_outside_any_box_reaches_a_target_node(data):
    """Property, on random 2-D grids (either axis periodic or bounded) and random boxes: at any
    state outside the box within two cells of it, the nearest node and every multilinear corner of
    non-zero weight at the state where the policy is read lie outside the box."""
    from occtoolbox.core.table_kernels import off_faces_all
    from occtoolbox.definition.grid import Axis, Grid
    from occtoolbox.definition.sets import Box, face_band

    axes, bounds = [], []
    for name in ("a", "b"):
        periodic = data.draw(st.booleans())
        n = data.draw(st.integers(6, 30))
        axis = Axis(name, 0.0, 1.0, n, periodic=periodic)
        lo = data.draw(st.floats(0.1, 0.6))
        width = data.draw(st.floats(0.0, 0.3))
        # faces anywhere: on nodes, between them, across the seam of a periodic axis
        if periodic and data.draw(st.booleans()):
            lo = -lo / 3
        axes.append(axis)
        bounds.append((name, lo, lo + width))
    grid = Grid(tuple(axes))
    box = Box(tuple(bounds))
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    x = np.array([rng.uniform(lo - 2 * a.step, hi + 2 * a.step, 4000)
                  for a, (_, lo, hi) in zip(axes, bounds, strict=True)])
    x = x[:, ~box.contains(grid, x)]
    band = face_band(grid, box)
    inside = box.contains(grid, grid.coordinates())
    read = np.empty_like(x)
    off_faces_all(x, band, False, read)
    assert not inside[grid.nearest_index(read)].any()
    # and nothing else moves: where the nearest node is outside, the state is read as it is
    untouched = ~inside[grid.nearest_index(x)]
    assert np.array_equal(read[:, untouched], x[:, untouched])
    off_faces_all(x, band, True, read)
    index, weight = grid.corner_weights(read)
    assert not (inside[index] & (weight > 1e-9)).any()


def test_a_lookup_name_that_is_neither_is_refused():
    """policy_read_states names its argument rather than reading an unknown lookup as nearest."""
    from occtoolbox import ArgumentError

    problem = _solve(_boat, "semi-lagrangian").problem
    with pytest.raises(ArgumentError, match="lookup"):
        problem.policy_read_states(np.zeros((2, 1)), "cubic")
