"""Transitions of the semi-Lagrangian chain (Camilli and Falcone, 1995; Debrabant and Jakobsen, 2013).

From grid state ``x`` under control ``u`` the chain

1. follows the drift for a step ``tau``, by ``substeps`` midpoint-rule steps. The step is the time in
   which the drift crosses ``courant`` cells on its fastest axis, shortened where the noise would
   jump too far (:func:`step_length`); it shrinks like h, so the interpolation diffusion
   ``h^2 / tau`` vanishes with h. The path stops, and ``tau`` ends, where it enters the avoid set or
   enters or leaves the target on the axes without noise (without noise on any axis, ``tau`` ends
   where the path crosses into the target, not at the end of that substep: :func:`entry_fraction`);
2. splits the noise into ``2 m`` points ``y +- sigma_d sqrt(2 c m tau) e_d``, one pair per noisy axis
   ``d`` (``m`` of them), each of probability ``1 / (2 m)``: mean ``b tau``, covariance
   ``2 c sigma^2 tau``, as local consistency needs (``c = 1/2`` for the Ito generator);
3. interpolates each point multilinearly to its ``2^ndim`` surrounding grid nodes. A point inside the
   target goes to the target whole. A point outside it may still have touched the target on the way:
   the noise path, conditioned on its end points, is a Brownian bridge, and :func:`bridge_hit` sends
   the probability that it crossed a target face to the target. Testing the end point alone would
   make the target look smaller by about ``0.58 sigma sqrt(tau)`` per face (Broadie, Glasserman and
   Kou, 1997), a bias that on the paper problem put U 6-45% above the closed loop.

At a bounded edge the drift's path is stopped (clipped) and noise points are mirrored, the discrete
image of a reflected diffusion; the upwind scheme reflects by dropping the outward rate. The result
is a chain with non-negative probabilities that sum to one, on ``2 m 2^ndim + 1`` neighbours per
state and control, so every solver runs on it unchanged.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import NamedTuple

import numba
import numpy as np

from occtoolbox.core.checks import require_memory
from occtoolbox.definition.sets import (
    Box,
    TargetFaces,
    face_corner_weights,
    segment_entry,
    target_faces,
    union_contains,
)
from occtoolbox.errors import DynamicsError


def _clip(grid, y: np.ndarray) -> np.ndarray:
    for d, axis in enumerate(grid.axes):
        if not axis.periodic:
            np.clip(y[d], axis.lo, axis.hi, out=y[d])
    return y


def _mirror(grid, z: np.ndarray) -> np.ndarray:
    """Reflect noise points at bounded edges (the image of a reflected diffusion), then clip."""
    for d, axis in enumerate(grid.axes):
        if not axis.periodic:
            z[d] = axis.lo + np.abs(z[d] - axis.lo)
            z[d] = axis.hi - np.abs(axis.hi - z[d])
    return _clip(grid, z)


def noisy_axes(fields) -> list[int]:
    """Axes with diffusion somewhere, for some control."""
    ndim = fields[0][1].shape[0]
    return [d for d in range(ndim) if any(np.any(sigma[d] > 0) for _, sigma, _ in fields)]


#: The noise of one step moves at most ``sqrt(courant h span / NOISE_SPAN)`` along an axis of length
#: ``span``: a jump that shrinks like sqrt(h), so that the chain stays consistent as h -> 0 (the
#: interpolation diffusion h^2 / tau vanishes only if tau shrinks more slowly than h^2).
NOISE_SPAN = 8.0


def step_length(problem, b: np.ndarray, sigma: np.ndarray, m: int) -> np.ndarray:
    """``tau`` per state: the time the drift takes to cross ``courant`` cells on its fastest axis,
    shortened where the noise would jump further than :data:`NOISE_SPAN` allows, and capped."""
    scheme = problem.scheme
    grid = problem.grid
    h = grid.steps[:, None]
    span = np.array([a.hi - a.lo for a in grid.axes])[:, None]
    spread = 2.0 * problem.diffusion_factor * max(m, 1)
    with np.errstate(divide="ignore"):
        by_drift = np.where(np.abs(b) > 0, scheme.courant * h / np.abs(b), np.inf)
        by_noise = np.where(sigma > 0, scheme.courant * h * span / (NOISE_SPAN * spread * sigma**2),
                            np.inf)
    tau = np.minimum(by_drift.min(axis=0), by_noise.min(axis=0))
    return np.minimum(tau, scheme.step_cap())


def entry_fraction(grid, box: Box, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Where the straight segments from ``start`` (outside ``box``) to ``end`` (inside) enter it,
    as a fraction of each segment (:func:`occtoolbox.definition.sets.segment_entry` with the box's
    own bounds)."""
    lo = np.full(grid.ndim, -np.inf)
    hi = np.full(grid.ndim, np.inf)
    for name, a, b in box.bounds:
        lo[grid.index(name)], hi[grid.index(name)] = a, b
    return segment_entry(grid, lo, hi, start, end)


def follow_drift(problem, x: np.ndarray, drift, tau: np.ndarray, start_in_avoid: np.ndarray,
                 watch: Box | None, what: str, exact_entry: bool = False, ends=None):
    """Midpoint-rule path of ``drift`` (a function of the states) over ``tau``, stopped where it
    enters the avoid set or enters or leaves ``watch`` (the target on the axes without noise).

    Returns the foot, the time taken and the time from which the path has been inside ``watch`` up
    to the foot (``inf`` if it is outside at the foot; 0 throughout for ``watch = None``).

    A path that enters ``watch`` during a substep is inside, on average, for its second half. With
    ``exact_entry`` (no axis has noise, so ``watch`` is the target and entering it ends the chain's
    path), the time taken ends instead where the substep's straight segment crosses into the box
    (:func:`entry_fraction`): charged to the end of the substep, a path that enters early in it
    would be charged up to a substep too much, and near the target that is a large part of a short
    time (the boat's states within 3 cells of its box, docs/validation.md, "Entering the target").

    With ``ends`` (increasing substep counts, the last ``scheme.substeps``) it returns instead the
    list of those three arrays as they stand after each of those substeps: the paths of shorter
    steps made of the same substeps (:func:`shared_rungs`).
    """
    grid = problem.grid
    substeps = problem.scheme.substeps
    records = []
    y = x.copy()
    n = x.shape[1]
    taken = np.zeros(n)
    stopped = ~np.isfinite(tau)
    started_inside = watch.contains(grid, x) if watch is not None else np.ones(n, dtype=bool)
    since = np.where(started_inside, 0.0, np.inf)
    h = np.where(stopped, 0.0, tau / substeps)
    for done in range(substeps):
        b1 = drift(y)
        mid = _clip(grid, y + 0.5 * h * b1)
        b2 = drift(mid)
        _check_finite(problem, x, what, b1, b2)
        before = y
        y = np.where(stopped, y, _clip(grid, y + h * b2))
        taken = np.where(stopped, taken, taken + h)
        if watch is not None:
            inside = watch.contains(grid, y)
            changed = ~stopped & (inside != started_inside)
            entered = changed & inside
            if exact_entry and entered.any():
                k = np.flatnonzero(entered)
                fraction = entry_fraction(grid, watch, before[:, k], y[:, k])
                taken[k] = taken[k] - h[k] * (1.0 - fraction)
                since[k] = taken[k]
                changed = changed & ~entered
                stopped = stopped | entered
            # entered during this substep: inside, on average, for its second half
            since = np.where(changed, np.where(inside, taken - 0.5 * h, np.inf), since)
            stopped = stopped | changed
        if problem.avoid:
            stopped |= ~start_in_avoid & union_contains(problem.avoid, grid, y)
        if ends is not None and done + 1 in ends:
            records.append((y.copy(), taken.copy(), since.copy()))
    return (y, taken, since) if ends is None else records


def _check_finite(problem, x, what: str, *drifts) -> None:
    for b in drifts:
        bad = ~np.isfinite(b)
        if bad.any():
            d, s = np.argwhere(bad)[0]
            state = ", ".join(f"{n}={v:.6g}" for n, v in zip(problem.grid.names, x[:, s],
                                                              strict=True))
            raise DynamicsError(
                f"drift on axis {problem.grid.names[d]} is {b[d, s]} on the semi-Lagrangian path "
                f"from state {state} {what}; the drift must be finite over the "
                "whole grid box: fix the dynamics, shrink the grid or lower the scheme's courant")


def _log_normal_expectation(kappa, centre, mean, var):
    """log E[exp(-kappa (centre - y)) 1{y < centre}] for y ~ N(mean, var), var > 0."""
    from scipy.special import log_ndtr  # here, not at import: an upwind solve never needs it

    sd = np.sqrt(var)
    return -kappa * (centre - mean) + 0.5 * kappa**2 * var + log_ndtr((centre - mean - kappa * var) / sd)


def bridge_hit(problem, d: int, start: np.ndarray, end: np.ndarray, tau: np.ndarray,
               since: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """:func:`_bridge_hit`, computed only at the states whose drift path was inside the target on
    the other axes during the step (``since < tau``): elsewhere it is 0, and on the paper grid
    those are nearly all states (the special functions cost 0.2 s a million states)."""
    candidates = np.flatnonzero(np.isfinite(since) & (since < tau) & (tau > 0))
    hit = np.zeros(start.shape[1])
    if candidates.size:
        hit[candidates] = _bridge_hit(
            problem, d, start[:, candidates], end[:, candidates], tau[candidates],
            since[candidates], rate[candidates] if np.ndim(rate) else rate)
    return hit


def _bridge_hit(problem, d: int, start: np.ndarray, end: np.ndarray, tau: np.ndarray,
                since: np.ndarray, rate: np.ndarray) -> np.ndarray:
    """Probability that the path touched the target within one step, through noise along axis ``d``.

    Conditioned on its end points ``start`` and ``end``, the path along a noisy axis is a Brownian
    bridge of variance rate ``rate`` (a constant drift does not change that). The other axes are inside
    the target from time ``since`` to the end of the step (on the drift's path). The probability that
    the bridge lies in the target interval at some time in ``[since, tau]`` is: the chance that it is
    inside at ``since``, plus, from either side, the expected chance that the bridge from there crosses
    the face, ``exp(-2 (c - y)(c - z) / (rate (tau - since)))``, which integrates in closed form
    against the Gaussian position ``y`` at ``since``. Testing the end point alone would make the target
    look smaller by about ``0.58 sqrt(rate tau)`` per face (Broadie, Glasserman and Kou, 1997).
    """
    from scipy.special import ndtr  # as in _log_normal_expectation

    grid = problem.grid
    n = start.shape[1]
    bounds = {name: (lo, hi) for name, lo, hi in problem.target.bounds}
    others = _restricted(problem.target, [grid.names[d]])
    if others is not None:  # the other noisy axes stand still in this branch: test them at its end
        since = np.where(others.contains(grid, end), since, np.inf)
    name = grid.names[d]
    if name not in bounds:
        return np.zeros(n)
    lo, hi = bounds[name]
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    # measured from the window's centre, on the branch the step starts on
    a = grid.axes[d].offset(start[d], centre)
    z = a + (end[d] - start[d])
    ok = np.isfinite(since) & (since < tau) & (tau > 0)
    t1 = np.where(ok, since, 0.0)
    left = np.where(ok, tau - t1, 1.0)
    mean = a + (z - a) * t1 / np.where(ok, tau, 1.0)
    var = np.maximum(rate * t1 * left / np.where(ok, tau, 1.0), 1e-300)
    sd = np.sqrt(var)
    with np.errstate(over="ignore", divide="ignore", invalid="ignore"):
        inside = ndtr((half - mean) / sd) - ndtr((-half - mean) / sd)
        # from below the interval: cross -half (certain if the bridge ends above it)
        k_low = 2.0 * np.maximum(-half - z, 0.0) / (rate * left)
        from_below = np.where(z >= -half, ndtr((-half - mean) / sd),
                              np.exp(_log_normal_expectation(k_low, -half, mean, var)))
        # from above: mirror the axis
        k_high = 2.0 * np.maximum(z - half, 0.0) / (rate * left)
        from_above = np.where(z <= half, ndtr((mean - half) / sd),
                              np.exp(_log_normal_expectation(k_high, -half, -mean, var)))
    p = np.clip(np.nan_to_num(inside + from_below + from_above, nan=0.0), 0.0, 1.0)
    return np.where(ok, p, 0.0)


def _restricted(target: Box, drop: list[str]) -> Box | None:
    """The target box on the axes not in ``drop`` (None if none is left)."""
    rest = tuple(b for b in target.bounds if b[0] not in drop)
    return Box(rest) if rest else None


#: States per block of the build: each block's work arrays (about 60 ndim doubles a state) stay
#: small, and the blocks run in threads.
BLOCK = 1 << 17


class _Setup(NamedTuple):
    """What every control's step shares: computed once per chain."""

    axes: list[int]  # noisy axes
    jumps: int  # 2 m 2^ndim + 1
    target_node: int  # where the target branch points (-1: no target)
    in_avoid: np.ndarray  # grid states inside the avoid set
    watch: Box | None  # the target on the axes without noise, watched along the drift
    faces: TargetFaces | None  # the target as the interpolation reads it (None: no target)


def _steps(problem, setup: _Setup, drift, x, b, sigma, in_avoid, what: str, rungs):
    """The jumps of one or more steps from the grid states ``x`` under ``drift``, along one path.

    ``rungs`` holds ``(substeps, prob, nbr)`` per step: the step ends after that many of
    ``problem``'s substeps (its scheme's ``substeps`` for the last), and its jumps are written
    into ``prob`` and ``nbr`` (``(n, J)``, views of the chain's arrays: every column is written).
    Returns each step's holding times ``(n,)``. ``b`` and ``sigma`` are drift and diffusion at
    those states, ``in_avoid`` whether each lies in the avoid set. Every state's jumps depend on
    that state alone, so any block of states gives the rows of the whole grid's step."""
    grid = problem.grid
    n = x.shape[1]
    axes, watch = setup.axes, setup.watch
    m = len(axes)
    branches = max(2 * m, 1)
    corners_per = 2 ** grid.ndim
    has_target = setup.target_node >= 0
    spread = 2.0 * problem.diffusion_factor
    tau = step_length(problem, b, sigma, m)
    can_move = np.isfinite(tau) & ((np.abs(b) > 0).any(axis=0) | (sigma > 0).any(axis=0))
    ends = follow_drift(problem, x, drift, np.where(can_move, tau, np.inf), in_avoid, watch, what,
                        exact_entry=m == 0, ends=[substeps for substeps, _, _ in rungs])
    held = []
    for (foot, taken, since), (_, prob, nbr) in zip(ends, rungs, strict=True):
        moving = can_move & (taken > 0)
        branch_points = [(None, foot)] if m == 0 else []
        for d in axes:
            amplitude = sigma[d] * np.sqrt(spread * m * taken)
            for sign in (1.0, -1.0):
                z = foot.copy()
                z[d] = z[d] + sign * amplitude
                branch_points.append((d, z))
        to_target = np.zeros(n)
        for i, (d, z) in enumerate(branch_points):
            # a point beyond an edge crossed whatever target or avoid set touches that edge (clip
            # to test it); otherwise it is mirrored back, as a reflected diffusion is
            clipped = _clip(grid, z.copy())
            stays = (union_contains(problem.avoid, grid, clipped) if problem.avoid else
                     np.zeros(n, bool))
            hit = np.zeros(n)
            if has_target:
                hit = problem.target.contains(grid, clipped).astype(float)
                if d is not None:
                    rate = spread * m * sigma[d] ** 2
                    hit = np.maximum(hit, bridge_hit(problem, d, x, z, taken, since, rate))
            z = np.where(stays | (hit >= 1.0), clipped, _mirror(grid, z))
            # the target's faces where they are, not at its nodes: a point beside a face that lies
            # between nodes sends that part of its weight to the target at the face
            idx, w, at_face = face_corner_weights(grid, setup.faces, z) if has_target else (
                *grid.corner_weights(z), 0.0)
            cols = slice(i * corners_per, (i + 1) * corners_per)
            prob[:, cols] = np.where(moving[:, None], w * ((1.0 - hit) / branches)[:, None], 0.0)
            nbr[:, cols] = idx
            to_target += (hit + (1.0 - hit) * at_face) / branches
        prob[:, -1] = np.where(moving, to_target, 0.0)
        nbr[:, -1] = max(setup.target_node, 0)
        held.append(np.where(moving, taken, np.inf))
    return held


def transitions(problem, fields, dtype=np.float64, controls=None):
    """Probabilities ``(n, K, J)``, neighbours ``(n, K, J)`` (int32) and holding times ``(n, K)``.

    ``fields`` holds ``(b, sigma, cost)`` per control, already checked to be finite. Jumps
    ``i 2^ndim ... (i + 1) 2^ndim - 1`` are the corners of branch ``i``; the last jump goes to the
    target and carries what the branches took there. Each control is held for the whole step,
    except one given as a function (below). ``controls`` (default: the problem's control values)
    gives the control of each field: a vector, one value per state (shape ``(m, n)``, for the chain
    of one feedback law), or a function of the states, ``(ndim, n) -> (m, n)``, that the drift
    reads at every point of the path it follows (a lookup table as it is flown: the control changes
    where the path crosses into another cell).
    """
    return _transitions([problem], fields, dtype, controls)[0]


def ladder_transitions(problem, fields, dtype=np.float64) -> list[tuple]:
    """:func:`transitions` for each step length of ``problem.scheme.courants``, in that order, each
    rung with at least a substep a cell (``Scheme.with_courant``).

    Rungs whose substeps are one and the same substep are built from one path
    (:func:`shared_rungs`): the longest one's, read after each shorter one's substeps. Those are the
    same operations on the same numbers, so each rung's arrays are those of its own build to the
    bit; on the ladder [1, 2, 4, 8, 16, 32] the drift is followed for 40 substeps instead of 68.
    """
    rungs = [replace(problem, scheme=problem.scheme.with_courant(c)) for c in problem.scheme.courants]
    fields = list(fields)
    n, K = problem.grid.size, len(fields)
    J = max(2 * len(noisy_axes(fields)), 1) * 2 ** problem.grid.ndim + 1
    # every step's arrays, and the joined chain while they are copied into it
    require_memory(f"the chain of {len(rungs)} step lengths",
                   2 * len(rungs) * n * K * (J * (np.dtype(dtype).itemsize + 4) + 8),
                   "use fewer step lengths ([scheme] courants)")
    parts: dict[int, tuple] = {}
    for group in shared_rungs(rungs):
        parts.update(zip(group, _transitions([rungs[i] for i in group], fields, dtype), strict=True))
    return [parts[i] for i in range(len(rungs))]


def shared_rungs(rungs) -> list[list[int]]:
    """Groups of rung indices (increasing) whose paths are the first substeps of the group's last.

    A rung of courant ``c`` with ``c`` substeps takes substeps of ``tau / c``, the time to cross one
    cell on the fastest axis (or the noise's share of one). Where ``c`` is a power of two, ``tau``
    is ``c`` times the one-cell step exactly in floating point (scaling by a power of two rounds
    nothing), so such rungs share their substeps bit for bit. A capped step (``max_step``) ends
    where the cap says, and is built alone.
    """
    shareable, alone = [], []
    for i, rung in enumerate(rungs):
        scheme = rung.scheme
        c = scheme.courant
        power_of_two = c >= 1 and float(c).is_integer() and (int(c) & (int(c) - 1)) == 0
        if power_of_two and scheme.substeps == int(c) and scheme.max_step is None:
            shareable.append(i)
        else:
            alone.append([i])
    return ([shareable] if shareable else []) + alone


def _transitions(rungs, fields, dtype, controls=None) -> list[tuple]:
    """``(prob, nbr, dt)`` of each problem of ``rungs`` (the same problem with step lengths that
    end after the first substeps of the last one's: one problem, or a group of
    :func:`shared_rungs`), from one path a state and control."""
    problem = rungs[-1]
    fields = list(fields)  # every control's noise decides the branches, so all are needed at once
    grid = problem.grid
    n, K = grid.size, len(fields)
    axes = noisy_axes(fields)
    J = max(2 * len(axes), 1) * 2 ** grid.ndim + 1
    # the chains (probabilities and int32 neighbours), the fixed-policy system (weights and
    # neighbours) and the build's work arrays
    what_for = (f"the semi-Lagrangian chain of {n:,} states x {K} controls x {J} jumps"
                + (f" x {len(rungs)} step lengths" if len(rungs) > 1 else ""))
    require_memory(what_for,
                   n * (len(rungs) * K * J * (np.dtype(dtype).itemsize + 4) + J * 12)
                   # a block's work arrays, and the path where each shorter step ends
                   + numba.get_num_threads() * min(n, BLOCK) * (60 * grid.ndim
                                                                + len(rungs) * (grid.ndim + 2)) * 8,
                   "use fewer grid points or controls, or the upwind scheme")
    has_target = problem.target is not None and bool(problem.target_mask.any())
    setup = _Setup(
        axes, J, int(np.argmax(problem.target_mask)) if has_target else -1,
        union_contains(problem.avoid, grid, problem.coordinates) if problem.avoid else
        np.zeros(n, dtype=bool),
        # the noisy axes are handled by the branches and their bridges
        _restricted(problem.target, [grid.names[d] for d in axes]) if has_target else None,
        target_faces(grid, problem.target) if has_target else None)
    out = [(np.empty((n, K, J), dtype=dtype), np.empty((n, K, J), dtype=np.int32),
            np.empty((n, K))) for _ in rungs]
    ends = [rung.scheme.substeps for rung in rungs]
    controls = problem.controls.values if controls is None else controls
    x = problem.coordinates
    blocks = [slice(lo, min(lo + BLOCK, n)) for lo in range(0, n, BLOCK)]
    for k, (u, (b, sigma, _)) in enumerate(zip(controls, fields, strict=True)):
        along_path = callable(u)
        per_state = along_path or np.ndim(u) > 1
        what = "under the policy" if per_state else f"with control {u.tolist()}"

        def block_step(sl, u=u, b=b, sigma=sigma, per_state=per_state, what=what, k=k,
                       along_path=along_path):
            u_sl = u if along_path else u[:, sl] if per_state else u

            def drift(y):
                return problem.sde.evaluate(y, u_sl(y) if along_path else u_sl)[0]

            # written into the chains in place, without a copy of the block's rows
            held = _steps(problem, setup, drift, x[:, sl], b[:, sl], sigma[:, sl],
                          setup.in_avoid[sl], what,
                          [(end, prob[sl, k], nbr[sl, k]) for end, (prob, nbr, _) in
                           zip(ends, out, strict=True)])
            for (_, _, dt), times in zip(out, held, strict=True):
                dt[sl, k] = times

        # numpy and scipy's ufuncs release the GIL, so blocks run in parallel in threads; the
        # blocks' work arrays, not the whole grid's, are what the build holds on top of the chain
        with ThreadPoolExecutor(max(1, min(numba.get_num_threads(), len(blocks)))) as pool:
            list(pool.map(block_step, blocks))  # re-raises a block's exception (DynamicsError)
    return out
