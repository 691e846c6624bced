"""The semi-Lagrangian chain: local consistency, the bridge correction, files and hashes."""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from occtoolbox import SDE, Axis, Box, ControlSet, Costs, Grid, ProblemFileError, SegmentProblem, SolveOptions
from occtoolbox.chains.chain import build_chain
from occtoolbox.chains.semi_lagrangian import bridge_hit
from occtoolbox.definition.problem_file import load_problem, problem_from_dict, read_toml
from occtoolbox.definition.scheme import Scheme
from occtoolbox.definition.sets import cells_outside, face_corner_weights, target_faces
from occtoolbox.errors import AccuracyWarning, ArgumentError
from occtoolbox.problems import path
from occtoolbox.solving.segment import solve_segment
from occtoolbox.verification.closed_loop import closed_loop, sample_states

from reference_problems import brownian_exact, brownian_exit

SL = Scheme("semi-lagrangian")


def constant_plane(b=(0.3, -0.2), sigma=(0.0, 0.25), n=41):
    """dx = b dt + sigma dw on a periodic square: constant coefficients, no boundary in the way."""
    grid = Grid((Axis("x", -np.pi, np.pi, n, periodic=True), Axis("y", -np.pi, np.pi, n,
                                                                  periodic=True)))
    return SegmentProblem(
        grid, SDE(lambda x, u, p: np.stack([np.full(x.shape[1], b[0]), np.full(x.shape[1], b[1])]),
                  lambda x, u, p: np.stack([np.full(x.shape[1], sigma[0]),
                                            np.full(x.shape[1], sigma[1])])),
        ControlSet.from_bounds({"u": (0.0, 0.0, 1)}), Box.of(x=(3.0, 3.1)),
        costs=Costs(1.0, 0.0), scheme=SL)


def test_local_consistency_moments():
    """Mean displacement b tau exactly (linear interpolation keeps linear functions); variance
    sigma^2 tau on the noisy axis plus at most the interpolation's h^2/4 on each axis."""
    problem = constant_plane()
    chain = build_chain(problem)
    x = problem.coordinates
    far = np.flatnonzero(np.abs(x[0]) < 1.5)  # away from the target at x = 3
    h = problem.grid.steps
    span = 2 * np.pi
    for s in far[::97]:
        p, t, tau = chain.prob[s, 0], chain.neighbours[s, 0], chain.dt[s, 0]
        assert p.min() >= 0 and abs(p.sum() - 1) < 1e-12
        dx = np.mod(x[:, t] - x[:, [s]] + span / 2, span) - span / 2
        mean = dx @ p
        np.testing.assert_allclose(mean, [0.3 * tau, -0.2 * tau], atol=1e-12)
        var = ((dx - mean[:, None]) ** 2) @ p
        assert 0.0 <= var[0] <= h[0] ** 2 / 4 + 1e-12
        assert 0.25**2 * tau - 1e-12 <= var[1] <= 0.25**2 * tau + h[1] ** 2 / 4 + 1e-12


def test_step_is_courant_cells_of_drift():
    problem = constant_plane(sigma=(0.0, 0.0))
    chain = build_chain(problem)
    h = problem.grid.steps[0]
    free = chain.status == 0
    # the drift crosses 3 cells on its fastest axis (x, at 0.3) unless the path stops at the target
    assert np.isclose(np.median(chain.dt[free, 0]), 3 * h / 0.3)
    assert chain.prob.shape[2] == 2**2 + 1  # one branch (no noise) of 4 corners, and the target


def test_bridge_probability_matches_closed_form():
    """A path from a to z with the face c above both crosses with exp(-2 (c-a)(c-z) / (s^2 tau))."""
    grid = Grid((Axis("x", 0.0, 10.0, 11),))
    problem = SegmentProblem(grid, SDE(lambda x, u, p: np.zeros_like(x),
                                       lambda x, u, p: np.ones_like(x)),
                             ControlSet.from_bounds({"u": (0.0, 0.0, 1)}), Box.of(x=(6.0, 7.0)),
                             costs=Costs(1.0, 0.0))
    a = np.array([[3.0, 3.0, 8.5, 3.0]])
    z = np.array([[4.0, 6.5, 9.0, 9.5]])
    tau = np.full(4, 2.0)
    p = bridge_hit(problem, 0, a, z, tau, np.zeros(4), 1.0)
    below = math.exp(-2 * (6 - 3) * (6 - 4) / 2.0)
    above = math.exp(-2 * (8.5 - 7) * (9 - 7) / 2.0)
    np.testing.assert_allclose(p, [below, 1.0, above, 1.0], rtol=1e-12)
    # watched only over the last half of the step: the bridge's position at tau/2 is Gaussian
    late = bridge_hit(problem, 0, a[:, :1], z[:, :1], tau[:1], np.array([1.0]), 1.0)[0]
    rng = np.random.default_rng(1)
    y = 3.5 + math.sqrt(0.5) * rng.standard_normal(400_000)
    mc = np.mean(np.where(y >= 6, 1.0, np.exp(-2 * np.maximum(6 - y, 0) * 2 / 1.0)))
    assert abs(late - mc) < 4 * math.sqrt(mc * (1 - mc) / y.size) + 1e-4
    assert late < below


def test_brownian_exit_near_the_target():
    """The bridge removes the sqrt(tau) boundary layer: the error next to the target shrinks with h
    (it was 0.31 at n = 21 and 0.05 at n = 161 when the chain tested only the end of each step)."""
    errs = []
    for n in (41, 161):
        problem = brownian_exit(n).with_(scheme=SL)
        _, _, bk = solve_segment(problem)
        x = problem.coordinates[0]
        near = x > 1.5
        errs.append(np.abs(bk.value - brownian_exact(x))[near].max())
    assert errs[1] < 0.012 and errs[1] < errs[0] / 2.5, errs


def test_scheme_in_problem_file(tmp_path):
    data = read_toml(path("multi_vehicle_intercept.toml"))
    data["axis"][0]["n"] = 20
    data["axis"][1]["step"] = data["axis"][2]["step"] = 15
    data["target"] = {"r": [5, 15], "phi": [-15, 15], "alpha": [-30, 30]}
    data["scheme"] = {"name": "semi-lagrangian", "courant": 2, "substeps": 3}
    problem = problem_from_dict(data, "sl.toml")
    assert problem.scheme == Scheme("semi-lagrangian", courant=2.0, substeps=3)
    chain = build_chain(problem)
    assert not chain.structured and chain.neighbours.shape == (problem.grid.size, 3, 2 * 8 + 1)
    for bad, key in (({"name": "upwinds"}, "scheme.name"), ({"name": "semi-lagrangian", "tau": 1},
                     "scheme.tau"), ({"name": "semi-lagrangian", "courant": -1}, "scheme.courant"),
                     ({"accuracy": "fast", "courant": 2}, "scheme")):
        data["scheme"] = bad
        with pytest.raises(ProblemFileError, match=key.replace(".", r"\.")):
            problem_from_dict(data, "sl.toml")


def test_options_are_validated():
    for kwargs in ({"name": "sl"}, {"name": "semi-lagrangian", "courant": 0},
                   {"name": "semi-lagrangian", "courant": 80},
                   {"name": "semi-lagrangian", "substeps": 0},
                   {"name": "semi-lagrangian", "max_step": float("nan")},
                   {"name": "upwind", "substeps": 8}):
        with pytest.raises(ArgumentError):
            Scheme(**kwargs)


def test_upwind_hash_unchanged_and_scheme_changes_it():
    """Saved paper-grid controllers stay valid: the upwind problem's hash is the one of the previous
    build. A semi-Lagrangian problem is a different discrete problem."""
    problem = load_problem(path("multi_vehicle_intercept.toml"))
    assert problem.hash.startswith("80ad658d1857")
    assert problem.with_(scheme=SL).hash != problem.hash


def test_semi_lagrangian_solvers_agree_on_coarse_intercept():
    """mca-vi and mca-pi reach the same V on the semi-Lagrangian chain, and its U is finite."""
    from reference_problems import coarse_intercept

    problem = coarse_intercept(20, "sl").with_(scheme=SL)
    tight = SolveOptions(tol=1e-7, max_iterations=200_000)
    _, vi, _ = solve_segment(problem, method="mca-vi", options=tight)
    _, pi, bk = solve_segment(problem, method="mca-pi", options=tight)
    assert vi.success and pi.success and bk.success
    free = build_chain(problem).status == 0
    assert np.abs(vi.value[free] - pi.value[free]).max() <= vi.error_bound + pi.error_bound
    assert np.isfinite(bk.value).all() and (bk.value >= 0).all()


@pytest.mark.slow
def test_accurate_file_is_closer_to_the_closed_loop_than_the_paper_chain():
    """On the paper grid the accurate file's U (semi-Lagrangian, extrapolated over the policy's
    grids) is much nearer the closed-loop Monte Carlo mean than the upwind U (measured at 20 random
    states: median -0.7% against +19%)."""
    from occtoolbox.verification.closed_loop import closed_loop

    states = np.array([[100, 0, np.pi], [60, 0.5, 2.0], [30, -1.0, 0.3], [150, 2.5, -2.0],
                       [80, -2.0, 1.0]]).T
    biases = {}
    for name in ("multi_vehicle_intercept.toml", "multi_vehicle_intercept_accurate.toml"):
        controller, hjb, bk = solve_segment(load_problem(path(name)))
        assert hjb.success and bk.success
        result = closed_loop(controller, states, runs=2000, dt=0.05, seed=5)
        biases[name] = np.array([s.bias for s in result.states])
    upwind, sl = biases.values()
    assert (upwind > 0.05).all()
    assert np.median(np.abs(sl)) < 0.3 * np.median(upwind), biases
    assert np.abs(sl).max() < 0.06, biases  # 2000 runs: the Monte Carlo CI alone is about 2%


#: Paths a state in the as-flown accuracy test: CI95 half-widths of 0.6-1.4% of MC here.
RUNS_AS_FLOWN = 16_000


@pytest.mark.slow
@pytest.mark.parametrize("sample_seed", [1, 2])
def test_accurate_file_meets_the_accuracy_target_as_flown(sample_seed):
    """The accuracy issue's measure at 20 random grid states, the closed loop as flown (free edges:
    r beyond R_max is clipped for the lookup only, which bk_margin models) at dt = 0.025, where the
    flight has settled (halving dt again moved its mean by +0.01%; docs/validation.md, "How many
    runs the check needs"): |U - MC| <= max(2% of MC, CI95) at >= 19 of 20, and the mean bias
    over the 20 states within 0.5% (the issue's allowance for the time step) plus three of its
    standard errors. The controller is flown as its U assumes, its controls interpolated
    (``[solver] lookup = "linear"``, the accurate preset's): flown by the nearest node, U was
    +1.26% +- 0.13% and +0.95% +- 0.18% above the flight (19 and 20 of 20 within), the bias
    of an extrapolation whose grids' errors fell by 1.69 per halving instead of 2.

    With :data:`RUNS_AS_FLOWN` paths a state: at 4000 the CI95 half-width is about 1.9% of MC,
    so the 2% floor no longer dominates it and a U that is 0.5-1% above the flight (as this one
    is, measured with 16,000 runs) fails at two states or more of 20 about as often as not (seed
    1 gave 20 of 20 on one build and 15 on the next, whose flight differed from it by -0.2 +- 0.2%
    in the mean over the 20 states)."""
    from occtoolbox.verification.closed_loop import closed_loop, sample_states

    controller, hjb, bk = _accurate()
    assert hjb.success and bk.success and bk.method == "kolmogorov-richardson"
    result = closed_loop(controller, sample_states(controller, 20, sample_seed), runs=RUNS_AS_FLOWN,
                         dt=0.025, seed=sample_seed, edges="free")
    assert result.lookup == "linear"
    assert sum(s.within for s in result.states) >= 19, result
    bias, se = result.mean_bias
    print(f"seed {sample_seed}: {sum(s.within for s in result.states)} of 20 within, mean bias "
          f"{100 * bias:+.2f}% +- {100 * se:.2f}%, estimate covers {result.covered}")
    assert abs(bias) <= 0.005 + 3 * se, (bias, se)


@pytest.mark.slow
@pytest.mark.parametrize("sample_seed", [1, 2])
def test_accurate_file_error_estimate_covers_the_closed_loop(sample_seed):
    """The a posteriori estimate covers the error as flown, |U - MC| <= U_error + CI95, at >= 18 of
    20 random states (measured: 20 of 20 on both samples, with the MC seeded 23)."""
    from occtoolbox.verification.closed_loop import closed_loop, sample_states

    controller, hjb, bk = _accurate()
    assert hjb.success and bk.success and controller.error_grid is not None
    result = closed_loop(controller, sample_states(controller, 20, sample_seed), runs=4000, dt=0.05,
                         seed=sample_seed, edges="free")
    print(f"seed {sample_seed}: the estimate covers {result.covered} of 20")
    assert result.covered >= 18, result.to_dict()


@pytest.mark.slow
def test_accurate_file_flags_the_states_where_its_expected_time_is_off():
    """The states that kolmogorov-richardson flags as uncertain lie next to the target, and there U
    is far less accurate than at random states (within 2% at 20 of 20 there): at 6 of them
    (seeded), flown 4000 times, |U - MC| > 2% of MC at >= 5, and the error estimate, which says how
    far off U may be there, covers the error at >= 4. Measured with the controls interpolated (the
    accurate preset's law): off by -36%, -16%, -4.6%, +4.7%, -22% and +8.2%, covered at 5 of 6
    (flown by the nearest node, as U then assumed: 6 of 6 off by more than 10%)."""
    from occtoolbox.verification.closed_loop import closed_loop

    controller, hjb, bk = _accurate()
    assert hjb.success and bk.success
    flagged = bk.info["uncertain_index"]
    assert 0 < flagged.size < 0.01 * controller.problem.grid.size
    # next to the target in range and bearing, the heading possibly far from the tail sector
    # (measured: r up to 27.1 with the controls interpolated, the accurate preset's law; 366
    # states, r in [7, 21], phi in [-40, 35] deg, within 16 cells counting alpha, flown by the
    # nearest node; 803 within 12 cells before the chains read the policy along their paths)
    assert controller.problem.coordinates[0, flagged].max() <= 30.0
    assert bk.info["uncertain_cells_from_target"] <= 16
    pick = np.random.default_rng(3).choice(flagged, 6, replace=False)
    result = closed_loop(controller, controller.problem.coordinates[:, pick], runs=4000, dt=0.05,
                         seed=3)
    off = [abs(s.bias) > 0.02 for s in result.states]
    print(f"{flagged.size} flagged, r up to {controller.problem.coordinates[0, flagged].max():.1f}, "
          f"{bk.info['uncertain_cells_from_target']} cells; {sum(off)} of 6 off by > 2%, the "
          f"estimate covers {result.covered}")
    assert sum(off) >= 5, result
    assert result.covered >= 4, result.to_dict()


@functools.cache
def _accurate():
    return solve_segment(load_problem(path("multi_vehicle_intercept_accurate.toml")))


def test_entry_fraction_is_where_a_segment_crosses_into_the_box():
    """The slab method: the last face crossed on the way in, on bounded and periodic axes."""
    from occtoolbox.chains.semi_lagrangian import entry_fraction

    plane = Grid((Axis("x", -2.0, 2.0, 41), Axis("y", -2.0, 2.0, 41)))
    box = Box.of(x=(0.0, 1.0), y=(0.0, 1.0))
    start = np.array([[-1.0, -1.0, 1.5], [-1.0, 0.5, -0.5]])
    end = np.array([[0.5, 0.5, 0.9], [0.5, 0.5, 0.7]])
    # through the corner's two faces at 2/3 of the way; through x = 0 alone; up through y = 0 at
    # 5/12 of the way and down through x = 1 at 5/6: the later one
    np.testing.assert_allclose(entry_fraction(plane, box, start, end), [2 / 3, 2 / 3, 5 / 6],
                               rtol=1e-12)
    ring = Grid((Axis("a", -np.pi, np.pi, 72, periodic=True),))
    deg = np.pi / 180
    window = Box.of(a=(-175 * deg, -170 * deg))
    # from 175 deg up across the seam to 190 deg (= -170 deg): the face at 185 deg (= -175 deg)
    # is 10 of its 15 degrees on; and from -160 deg down to -172 deg: the face at -170 at 10/12
    np.testing.assert_allclose(
        entry_fraction(ring, window, np.array([[175 * deg, -160 * deg]]),
                       np.array([[190 * deg, -172 * deg]])), [2 / 3, 10 / 12], rtol=1e-12)


def test_a_noise_free_line_is_charged_its_exact_time():
    """dx = u dt, |u| <= 1, to the target x <= 0.5 on a grid of step 0.1: V and U are x - 0.5 at
    every node, to rounding. A step that enters the target is charged until it crosses the face:
    charged to the end of the substep it crossed in, the node at 0.6 took 0.1125 (courant 1.5,
    4 substeps of 0.0375) and its error spread to every node behind it."""
    definition = {"name": "line", "axis": [{"name": "x", "lo": 0.0, "hi": 2.0, "n": 21}],
                  "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 2}],
                  "drift": {"x": "u"}, "target": {"x": [0.0, 0.5]},
                  "costs": {"running": 1, "penalty": 0},
                  "scheme": {"name": "semi-lagrangian", "courant": 1.5},
                  "solver": {"tol": 1e-12, "bk_tol": 1e-12}}
    problem = problem_from_dict(definition)
    controller, hjb, bk = solve_segment(problem)
    x = problem.coordinates[0]
    free = x > 0.5 + 1e-9
    assert hjb.success and bk.success
    np.testing.assert_allclose(controller.value_grid.ravel()[free], x[free] - 0.5, atol=1e-9)
    np.testing.assert_allclose(controller.time_grid.ravel()[free], x[free] - 0.5, atol=1e-9)
    # the grid with every step doubled gets the same exact times, so the estimate is 0
    assert controller.error_grid is not None and controller.error_grid.max() <= 1e-9


def test_a_point_beside_a_face_between_nodes_reads_the_face_where_it_is():
    """1-D, nodes every 0.2, the box [-0.5, 0.5]: the face lies half-way between the nodes -0.6
    and -0.4. A point outside interpolates between the outer node and the face (its distances to
    them), not the inner node; a node, a point in the box and a point beside a face on a node keep
    their plain weights."""
    grid = Grid((Axis("x", -1.0, 1.0, 11),))
    faces = target_faces(grid, Box.of(x=(-0.5, 0.5)))
    z = np.array([[-0.55, 0.58, -0.6, -0.45, 0.7]])
    index, weight, face = face_corner_weights(grid, faces, z)
    nodes = grid.axes[0].points[index]
    np.testing.assert_allclose(nodes[:2], [[-0.6, -0.4], [0.4, 0.6]])
    np.testing.assert_allclose(weight[0], [0.5, 0.0])  # half-way from -0.6 to the face at -0.5
    np.testing.assert_allclose(face[:2], [0.5, 0.2])
    np.testing.assert_allclose(weight[1], [0.0, 0.8])  # 0.02 from 0.6, 0.08 from the face
    plain_index, plain = grid.corner_weights(z[:, 2:])
    np.testing.assert_array_equal(index[2:], plain_index)
    np.testing.assert_allclose(weight[2:], plain, atol=1e-15)
    assert np.all(face[2:] == 0.0)
    # the point's mean is kept: the face takes its share at x = -0.5 and 0.5
    np.testing.assert_allclose((weight[:2] * nodes[:2]).sum(axis=1) + face[:2] * [-0.5, 0.5],
                               z[0, :2])


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.booleans())
def test_face_weights_are_a_chain_step_that_never_reads_a_box_node_from_outside(seed, periodic):
    """3-D, a bounded and a periodic axis (or two bounded ones) and a box anywhere: for every point
    the weights are non-negative and with the face's share sum to one; a point outside the box
    puts no weight on a box node unless that node lies on a face; where the point's cell holds no
    box node the weights are the plain multilinear ones."""
    rng = np.random.default_rng(seed)
    axes = (Axis("x", -1.0, 1.0, int(rng.integers(5, 12))),
            Axis("y", -np.pi, np.pi, int(rng.integers(6, 14)), periodic=True) if periodic else
            Axis("y", -1.0, 1.0, int(rng.integers(5, 12))),
            Axis("z", 0.0, 1.0, int(rng.integers(4, 9))))
    grid = Grid(axes)
    bounds = {}
    for axis in axes:
        lo = rng.uniform(axis.lo, axis.hi)
        bounds[axis.name] = (lo, min(lo + rng.uniform(0.1, 0.6) * (axis.hi - axis.lo), axis.hi))
    box = Box.of(**bounds)
    faces = target_faces(grid, box)
    z = np.stack([rng.uniform(a.lo, a.hi, 4000) for a in axes])
    index, weight, face = face_corner_weights(grid, faces, z)
    assert weight.min() >= 0.0 and face.min() >= 0.0
    np.testing.assert_allclose(weight.sum(axis=1) + face, 1.0, atol=1e-12)
    coords = grid.coordinates()
    in_box = box.contains(grid, coords)
    outside = ~box.contains(grid, z)
    on_face = np.zeros(grid.size, dtype=bool)
    for d, axis in enumerate(axes):
        span = axis.hi - axis.lo if axis.periodic else np.inf
        for face_at in bounds[axis.name]:
            gap = coords[d] - face_at
            gap = np.mod(gap + span / 2, span) - span / 2 if axis.periodic else gap
            on_face |= np.abs(gap) <= 1e-9  # on a periodic axis, pi is -pi
    reads_box = (weight > 0) & in_box[index] & ~on_face[index]
    assert not reads_box[outside].any()
    plain_index, plain = grid.corner_weights(z)
    np.testing.assert_array_equal(index, plain_index)
    untouched = ~(in_box[index] & (plain > 0)).any(axis=1)
    np.testing.assert_allclose(weight[untouched], plain[untouched], atol=1e-14)
    assert np.all(face[untouched] == 0.0)


@pytest.mark.slow
def test_a_box_whose_faces_lie_between_nodes_meets_the_targets_as_flown():
    """A held-out problem as a user would write it: a unicycle at unit speed, noise on position
    (0.3) and heading, five turn rates, to the box [-0.45, 0.45]^2 on a 41^2 x 18 grid, whose
    faces lie half-way between the nodes 0.3 and 0.6. Against its own closed loop (2000 runs,
    dt 0.01): the random states within max(2%, CI95) at 14 of 16 or more, and the mean bias within
    5% beside the target (2 cells). Measured 15 of 16 (mean -0.79% +- 0.10%) and -3.4% +- 0.5%;
    with the faces read at the box's inner nodes, as before, 10 of 16 (-1.74%) and -11.8%."""
    data = {"name": "noisy_unicycle", "parameters": {"v": 1.0, "s": 0.3},
            "axis": [{"name": "x", "lo": -6.0, "hi": 6.0, "n": 41},
                     {"name": "y", "lo": -6.0, "hi": 6.0, "n": 41},
                     {"name": "th", "lo": -180, "hi": 180, "step": 20, "periodic": True,
                      "units": "deg"}],
            "control": [{"name": "w", "lo": -1.0, "hi": 1.0, "n": 5}],
            "drift": {"x": "v*cos(th)", "y": "v*sin(th)", "th": "w"},
            "diffusion": {"x": "s", "y": "s", "th": "0.3"},
            "target": {"x": [-0.45, 0.45], "y": [-0.45, 0.45]}, "costs": {"running": 1}}
    with pytest.warns(AccuracyWarning):
        controller, hjb, bk = solve_segment(problem_from_dict(data))
    assert hjb.success and bk.success
    problem = controller.problem
    cells = cells_outside(problem.target, problem.grid, problem.coordinates)
    near = np.flatnonzero(~problem.target_mask & (cells <= 2 + 1e-9))
    chosen = np.sort(np.random.default_rng(3).choice(near, 16, replace=False))
    beside = closed_loop(controller, problem.coordinates[:, chosen], runs=2000, dt=0.01, seed_=5)
    assert abs(beside.mean_bias[0]) <= 0.05, beside.mean_bias
    spread = closed_loop(controller, sample_states(controller, 16, 1), runs=2000, dt=0.01, seed_=5)
    assert sum(s.within_of(0.02) for s in spread.states) >= 14, [s.bias for s in spread.states]
