"""SegmentController lookups and save/load integrity."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

from occtoolbox import (
    ArgumentError,
    ControllerFileError,
    DimensionError,
    OutputExistsError,
    SegmentController,
)
from occtoolbox.solving.segment import _digest


def test_nearest_and_linear_lookups(small_intercept_controller):
    c = small_intercept_controller
    grid = c.grid
    coords = grid.coordinates()
    k = 1234
    x = coords[:, k]
    assert c.expected_time(x)[0] == c.time_grid[k]
    assert c.expected_time(x, "linear")[0] == pytest.approx(c.time_grid[k])
    # periodic wrap: phi + 2 pi is the same state
    y = x.copy()
    y[1] += 2 * np.pi
    assert c.expected_time(y, "linear")[0] == pytest.approx(c.time_grid[k])
    # linear lookup halfway between two alpha points is their mean (multilinear)
    step = grid.axes[2].step
    z = x.copy()
    z[2] += step / 2
    nxt = grid.nearest_index(x + np.array([0, 0, step]))[0]
    assert c.expected_time(z, "linear")[0] == pytest.approx(0.5 * (c.time_grid[k] + c.time_grid[nxt]))
    # r beyond R_max is clipped to R_max
    far = x.copy()
    far[0] = 1e4
    edge = x.copy()
    edge[0] = grid.axes[0].hi
    assert c.expected_time(far)[0] == c.expected_time(edge)[0]
    # batched
    assert c.control(coords[:, :7]).shape == (7,)
    with pytest.raises(DimensionError):
        c.expected_time(np.zeros(2))
    with pytest.raises(ArgumentError, match="lookup must be one of"):
        c.expected_time(x, "cubic")


def test_an_angle_lookup_is_the_direction_of_its_corners_unit_vectors():
    """Four corners of a cell at 11, 135, 135 and -135 degrees with weights 0.003, 0.495, 0.003
    and 0.499 (a graded boat's grid at its target's corner): the mean heading is about 180 degrees,
    the direction of the weighted unit vectors, in SegmentController's lookup and in the closed
    loop's kernel alike. Turning from the first corner's value gave about 0, a heading away from
    the target. Where the vectors cancel, both take the heaviest corner."""
    import math

    from occtoolbox.core.table_kernels import angle_lookup
    from occtoolbox.solving.segment import _corner_sum

    values = np.array([0.196, 2.356, 2.356, -2.356])  # flat order of a 2 x 2 grid
    weight = np.array([[0.003, 0.495, 0.003, 0.499]])  # corners in the kernel's bit order
    corners = np.array([[0, 2, 1, 3]])  # corner bit d picks the upper node on axis d
    expected = math.atan2(float((weight * np.sin(values[corners])).sum()),
                          float((weight * np.cos(values[corners])).sum()))
    assert abs(abs(expected) - math.pi) < 0.02
    ours = float(_corner_sum(values, corners, weight, True)[0])
    assert ours == pytest.approx(expected, abs=1e-12)
    lo, step = np.zeros(2), np.ones(2)
    n, periodic = np.array([2, 2]), np.zeros(2, dtype=np.bool_)
    # the state whose corner weights those are: t0 = 0.495 + 0.499 along axis 0, and so on
    t0 = weight[0, 1] + weight[0, 3]
    t1 = weight[0, 2] + weight[0, 3]
    X = np.array([[t0], [t1]])
    kernel = angle_lookup(values, X, 0, lo, step, n, periodic, True)
    # the weights of that state are products, close to the ones above: compare with its own mean
    w = np.array([(1 - t0) * (1 - t1), t0 * (1 - t1), (1 - t0) * t1, t0 * t1])
    own = math.atan2(float((w * np.sin(values[corners[0]])).sum()),
                     float((w * np.cos(values[corners[0]])).sum()))
    assert kernel == pytest.approx(own, abs=1e-12) and abs(abs(kernel) - math.pi) < 0.05
    opposite = np.array([0.5, 0.5 - math.pi, 0.5, 0.5 - math.pi])
    even = np.array([[0.25, 0.25, 0.25, 0.26]])
    assert float(_corner_sum(opposite, corners, even, True)[0]) == pytest.approx(0.5 - math.pi)


def _corner_by_definition(x, lo, step, n, periodic, corner):
    """Flat index and weight of one cell corner around ``x``, computed alone: the reference of
    ``cell_corners`` (bit ``d`` of ``corner`` picks the upper node on axis ``d``)."""
    import math

    flat, weight = 0, 1.0
    for d in range(len(x)):
        t = (x[d] - lo[d]) / step[d]
        if periodic[d]:
            t = t % n[d]
            k = math.floor(t)
        else:
            t = min(max(t, 0.0), n[d] - 1.0)
            k = min(math.floor(t), n[d] - 2)
        w = t - k
        if (corner >> d) & 1:
            k = (k + 1) % n[d] if periodic[d] else k + 1
        else:
            w = 1.0 - w
        flat = flat * int(n[d]) + int(k)
        weight *= w
    return flat, weight


def test_cell_corners_are_each_corner_computed_alone():
    """The compiled corners (each axis's cell found once, every corner built from it) equal each
    corner computed on its own, bit for bit, at random states, at nodes, beyond the clipped edges
    and across the periodic seam; and the linear lookups built on them are those corners' sums."""
    from occtoolbox.core.table_kernels import cell_corners, corner_arrays, grid_lookup

    rng = np.random.default_rng(7)
    lo, step = np.array([5.0, -np.pi, -np.pi]), np.array([199 / 99, np.pi / 36, np.pi / 36])
    n, periodic = np.array([100, 72, 72]), np.array([False, True, True])
    span = n * step
    X = rng.uniform(lo - 0.3 * span, lo + 1.3 * span, (400, 3)).T  # beyond the edges too
    nodes = lo[:, None] + step[:, None] * rng.integers(0, n, (50, 3)).T  # on nodes, the last too
    X = np.ascontiguousarray(np.hstack([X, nodes, [[lo[0] + span[0] - step[0]], [np.pi], [-np.pi]]]))
    flats, weights = corner_arrays(3)
    values = rng.standard_normal(int(n.prod()))
    for i in range(X.shape[1]):
        cell_corners(X, i, lo, step, n, periodic, flats, weights)
        want = [_corner_by_definition(X[:, i], lo, step, n, periodic, c) for c in range(8)]
        assert flats.tolist() == [f for f, _ in want]
        assert weights.tolist() == [w for _, w in want]  # exact: the same operations in order
        assert weights.sum() == pytest.approx(1.0, abs=1e-14) and weights.min() >= 0.0
        total = sum(w * values[f] for f, w in want if w != 0.0)
        assert grid_lookup(values, X, i, lo, step, n, periodic, True) == total


def test_save_load_roundtrip(tmp_path, small_intercept_controller, small_intercept):
    c = small_intercept_controller
    f = c.save(tmp_path / "c.npz")
    d = SegmentController.load(f, problem=small_intercept)
    np.testing.assert_array_equal(d.value_grid, c.value_grid)
    np.testing.assert_array_equal(d.time_grid, c.time_grid)
    np.testing.assert_array_equal(d.policy_grid, c.policy_grid)
    assert d.problem_hash == small_intercept.hash
    with pytest.raises(OutputExistsError, match="overwrite=True"):
        c.save(f)


def test_the_archive_deflates_what_shrinks_and_stores_doubles_as_they_are():
    """A table of few distinct values (a policy) is deflated; random doubles, which deflate would
    not halve, are stored; numpy.load reads both back bit for bit."""
    from occtoolbox.core._io import npz_bytes

    rng = np.random.default_rng(3)
    arrays = {"policy": rng.integers(0, 3, 300_000).astype(np.int8).repeat(4),
              "U": rng.uniform(10.0, 500.0, 300_000), "small": np.arange(5.0)}
    content = npz_bytes(arrays)
    with zipfile.ZipFile(io.BytesIO(content)) as archive:
        kinds = {i.filename: i.compress_type for i in archive.infolist()}
    assert kinds["policy.npy"] == zipfile.ZIP_DEFLATED
    assert kinds["U.npy"] == zipfile.ZIP_STORED
    with np.load(io.BytesIO(content)) as data:
        for name, array in arrays.items():
            np.testing.assert_array_equal(data[name], array)
            assert data[name].dtype == array.dtype


def _rewrite(path, mutate):
    with np.load(path) as data:
        arrays = {k: data[k].copy() for k in data.files}
    mutate(arrays)
    np.savez(path, **arrays)


def test_tampered_arrays_are_refused(tmp_path, small_intercept_controller):
    f = small_intercept_controller.save(tmp_path / "c.npz")

    def bump(a):
        a["U"][10] += 1.0
    _rewrite(f, bump)
    with pytest.raises(ControllerFileError, match="do not match their digest"):
        SegmentController.load(f)


def _edit_meta(change, redigest):
    def edit(a):
        meta = json.loads(a["meta"].tobytes())
        change(meta)
        if redigest:  # a careful forger recomputes the digest; the hashes still disagree
            meta["digest"] = _digest(meta, a)
        a["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    return edit


@pytest.mark.parametrize("redigest", [False, True])
def test_tampered_problem_is_refused(tmp_path, small_intercept_controller, redigest):
    f = small_intercept_controller.save(tmp_path / "c.npz")
    _rewrite(f, _edit_meta(lambda m: m["description"]["costs"].update(penalty=5.0), redigest))
    with pytest.raises(ControllerFileError,
                       match="does not match its hash" if redigest else "digest"):
        SegmentController.load(f)


@pytest.mark.parametrize("redigest", [False, True])
def test_edited_definition_is_refused(tmp_path, problems_dir, redigest):
    """The review's case: a drift edited in the embedded definition changed simulate's answer."""
    from occtoolbox import load_problem, solve_segment

    controller, _, _ = solve_segment(load_problem(problems_dir / "brownian_exit_1d.toml"))
    f = controller.save(tmp_path / "b.npz")
    _rewrite(f, _edit_meta(lambda m: m["definition"]["drift"].update(x="mu + 2*u"), redigest))
    with pytest.raises(ControllerFileError,
                       match="definition does not match" if redigest else "digest"):
        SegmentController.load(f)


def test_stale_and_corrupt_files_are_refused(tmp_path, small_intercept_controller, small_intercept):
    f = small_intercept_controller.save(tmp_path / "c.npz")
    other = small_intercept.with_(costs=type(small_intercept.costs)(1.0, 500.0))
    with pytest.raises(ControllerFileError, match="stale controller"):
        SegmentController.load(f, problem=other)
    broken = tmp_path / "broken.npz"
    broken.write_bytes(f.read_bytes()[:200])
    with pytest.raises(ControllerFileError, match=r"not a zip archive|not a valid"):
        SegmentController.load(broken)
    with pytest.raises(ControllerFileError, match="no such"):
        SegmentController.load(tmp_path / "missing.npz")
    assert zipfile.is_zipfile(f)


def test_parse_state_in_file_units(small_intercept_controller):
    c = small_intercept_controller
    x = c.parse_state("r=100, phi=90, alpha=-45")
    np.testing.assert_allclose(x, [100, np.pi / 2, -np.pi / 4])
    with pytest.raises(ArgumentError, match="missing"):
        c.parse_state("r=100")
    with pytest.raises(ArgumentError, match="not a number"):
        c.parse_state("r=abc,phi=0,alpha=0")


def test_embedded_definition_reloads_whatever_the_key_order(tmp_path, problems_dir):
    """The stored definition is canonical JSON (sorted keys); the problem it gives must have the same
    hash, so a saved paper controller loads without its problem file."""
    from occtoolbox import load_problem, problem_from_dict

    text = (problems_dir / "multi_vehicle_intercept.toml").read_text()
    shuffled = text.replace("r = [5, 15]\nphi = [-10, 10]\nalpha = [-20, 20]",
                            "alpha = [-20, 20]\nr = [5, 15]\nphi = [-10, 10]")
    assert shuffled != text
    f = tmp_path / "p.toml"
    f.write_text(shuffled)
    a, b = load_problem(problems_dir / "multi_vehicle_intercept.toml"), load_problem(f)
    assert a.hash == b.hash
    from occtoolbox.solving.segment import _jsonable

    canonical = json.loads(json.dumps(_jsonable(b.definition), sort_keys=True))
    assert problem_from_dict(canonical).hash == a.hash


def test_reprs_are_short_and_say_what_matters():
    """repr(SegmentProblem) was 1,982 characters and repr(SegmentController) 3,631 (issue 12)."""
    from occtoolbox import load_problem, solve_segment
    from occtoolbox.problems import path

    problem = load_problem(path("brownian_exit_1d.toml"))
    controller, _, _ = solve_segment(problem)
    for text, words in ((repr(problem), ["brownian_exit_1d", "41 grid", "3 controls", "upwind"]),
                        (repr(controller), ["brownian_exit_1d", "U in [", problem.hash[:12]])):
        assert len(text) < 300, text
        for word in words:
            assert word in text, (word, text)
