"""Numba kernels of the intercept simulator: relative state, lookups and capture test per step.

Two forms share the same per-vehicle arithmetic (the inlined helpers below):

- :func:`observe` and :func:`advance`, one step at a time, for a simulation driven from Python
  (any supervisor object);
- :func:`run_steps`, many steps in one call with rule (8) of Theorem 1 compiled in, for the
  library's own :class:`~occtoolbox.supervision.supervisor.SwitchingSupervisor`. It draws the
  heading noise from the same ``numpy.random.Generator`` in the same order, so both forms give the
  same numbers bit for bit (tests/test_intercept.py holds them to that).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from occtoolbox.core.table_kernels import (
    cell_corners,
    corner_arrays,
    corner_sum,
    grid_lookup,
    in_box,
    nearest_index,
    off_faces,
)

TWO_PI = 2.0 * math.pi

#: run_steps' status codes.
RUNNING, DONE, BAD_TIMES = 0, 1, 2


@njit(cache=True, inline="always")
def _wrap(a):
    return (a + math.pi) % TWO_PI - math.pi


@njit(cache=True, inline="always")
def _relative(px, py, pth, pv, gx, gy, gth, gw, i, j, X):
    """Eqs. (19)-(21) of run ``i``, vehicle ``j``, into column ``i`` of ``X``; a fourth row, where
    ``X`` has one, is the pursuer's speed (the 4-D speed segment), and a fifth the vehicle's turn
    rate (the 5-D segment with correlated steering)."""
    dx = gx[i, j] - px[i]
    dy = gy[i, j] - py[i]
    X[0, i] = math.hypot(dx, dy)
    X[1, i] = _wrap(math.atan2(dy, dx) - pth[i])
    X[2, i] = _wrap(gth[i, j] - pth[i])
    if X.shape[0] > 3:
        X[3, i] = pv[i]
    if X.shape[0] > 4:
        X[4, i] = gw[i, j]


@njit(cache=True, inline="always")
def _move(px, py, pth, pv, gx, gy, gth, gw, i, turn, accel, noise, speed_lo, speed_hi, v_g,
          steering, dt):
    """One explicit Euler step of run ``i``: the pursuer (1)-(3) at its speed ``pv[i]``, which the
    acceleration then changes within ``[speed_lo, speed_hi]``, and every vehicle (4)-(6).

    ``steering`` holds per vehicle ``(sigma sqrt(dt), dt / tau, sigma_omega sqrt(dt))``: a vehicle
    steers by white noise (the paper's (6)) or by its turn rate ``gw``, an Ornstein-Uhlenbeck
    process that the same noise drives; the unused terms are 0."""
    c, s = math.cos(pth[i]), math.sin(pth[i])
    px[i] += pv[i] * c * dt
    py[i] += pv[i] * s * dt
    pth[i] += turn * dt
    if accel != 0.0:
        pv[i] = min(max(pv[i] + accel * dt, speed_lo), speed_hi)
    for j in range(gx.shape[1]):
        gx[i, j] += v_g[j] * math.cos(gth[i, j]) * dt
        gy[i, j] += v_g[j] * math.sin(gth[i, j]) * dt
        gth[i, j] += gw[i, j] * dt + steering[j, 0] * noise[i, j]
        gw[i, j] += -gw[i, j] * steering[j, 1] + steering[j, 2] * noise[i, j]


@njit(cache=True, parallel=True)
def observe(px, py, pth, pv, gx, gy, gth, gw, start, size, lo, step, n, periodic, U, turn, accel,
            target_lo, target_hi, span, tol, band, linear, running, U_out, turn_out, accel_out,
            inside_out):
    """Relative state (19)-(21) of every (run, vehicle), its U, turn rate and acceleration, and
    whether it is in the target.

    Vehicle ``j`` reads its own controller: the tables ``U``, ``turn`` and ``accel`` (zero for a 3-D
    segment, whose pursuer keeps its speed) hold every controller's flat
    table end to end, vehicle ``j``'s at ``[start[j], start[j] + size[j])``, and row ``j`` of the
    grid and target arrays (``lo``, ``step``, ``n``, ``periodic``, ``target_lo``, ``target_hi``,
    ``span``, ``tol``, and ``band``: where the controls are read off the target's faces,
    ``SegmentProblem.face_band``) describes it. Vehicles sharing a controller share its table.

    The target test uses the unclipped state; lookups clip r at the grid's upper bound. This is the
    compiled form of :func:`occtoolbox.intercept.relative_state`, ``Box.contains`` and the
    controller's lookups; tests/test_intercept.py checks that they agree.
    """
    runs, N = gx.shape
    X = np.empty((lo.shape[1], runs))
    read = np.empty_like(X)  # where the controls are read: off the target's faces (off_faces)
    for j in range(N):
        # this vehicle's table and grid, taken once: views inside the parallel loop cost more
        # (atomic reference counts) than the lookups
        U_j, turn_j = U[start[j]:start[j] + size[j]], turn[start[j]:start[j] + size[j]]
        accel_j = accel[start[j]:start[j] + size[j]]
        lo_j, step_j, n_j, periodic_j = lo[j], step[j], n[j], periodic[j]
        t_lo, t_hi, span_j, tol_j, band_j = target_lo[j], target_hi[j], span[j], tol[j], band[j]
        for i in prange(runs):
            if not running[i]:
                continue
            _relative(px, py, pth, pv, gx, gy, gth, gw, i, j, X)
            inside_out[i, j] = in_box(X, i, t_lo, t_hi, periodic_j, span_j, tol_j)
            U_out[i, j] = grid_lookup(U_j, X, i, lo_j, step_j, n_j, periodic_j, linear)
            off_faces(X, i, band_j, linear, read, i)
            turn_out[i, j] = grid_lookup(turn_j, read, i, lo_j, step_j, n_j, periodic_j, linear)
            accel_out[i, j] = grid_lookup(accel_j, read, i, lo_j, step_j, n_j, periodic_j, linear)


@njit(cache=True, parallel=True)
def advance(px, py, pth, pv, gx, gy, gth, gw, turn, accel, noise, running, speed_lo, speed_hi,
            v_g, steering, dt):
    """One explicit Euler step of the pursuer (1)-(3) and the ground vehicles (4)-(6).

    ``v_g`` and ``steering`` hold one row per vehicle: each moves with its own problem's speed and
    steering (see :func:`_move`). ``turn`` and ``accel`` hold the active controller's controls per
    run.
    """
    for i in prange(gx.shape[0]):
        if running[i]:
            _move(px, py, pth, pv, gx, gy, gth, gw, i, turn[i], accel[i], noise, speed_lo,
                  speed_hi, v_g, steering, dt)


@njit(cache=True, error_model="numpy")
def _linear_reads(U, turn, accel, start, X, read, i, lo, step, n, periodic):
    """U at ``X[:, i]`` and both controls at ``read[:, i]`` of the tables at ``start``, read
    multilinearly, as :func:`~occtoolbox.core.table_kernels.grid_lookup` reads them. Its own work
    arrays: held by :func:`run_steps` itself, they slowed its nearest-node steps by a fifth."""
    flats, weights = corner_arrays(X.shape[0])
    cell_corners(X, i, lo, step, n, periodic, flats, weights)
    u = corner_sum(U, flats, weights, start)
    cell_corners(read, i, lo, step, n, periodic, flats, weights)
    return u, corner_sum(turn, flats, weights, start), corner_sum(accel, flats, weights, start)


@njit(cache=True, nogil=True)
def run_steps(k0, k_stop, steps, dt, px, py, pth, pv, gx, gy, gth, gw, start, size, lo, step, n,
              periodic, U, turn, accel, target_lo, target_hi, span, tol, band, linear, speed_lo,
              speed_hi, v_g, steering, rng, p, threshold, enabled, running, capture, captured_by,
              active, reference, times, turns, accels, noise, events, event_U, rec, record,
              record_U):
    """Steps ``k0 .. k_stop - 1`` of the whole simulation, rule (8) of Theorem 1 included.

    Each step observes every running run (capture test on the unclipped state, U and turn rate of
    every vehicle), applies the supervisor (``k = 0``: ``argmin U``; after: rule (8), skipped when
    ``enabled`` is false; ``threshold = -inf`` for none), and moves the runs still running with noise
    drawn from ``rng`` for every (run, vehicle), as ``rng.standard_normal((runs, N))`` would.

    Switches go to ``events`` (run, from, to) and ``event_U`` (t, U_i, U(tau^s), U_j). Run
    ``rec`` (``-1``: none) is recorded while it runs: per step a row of ``record`` (t, x, y, heading,
    active, then x, y of each vehicle) and of ``record_U``.

    Returns
    -------
    k : int
        The next step to take.
    status : int
        :data:`RUNNING`, :data:`DONE` (every run captured, or the last step taken) or
        :data:`BAD_TIMES` (a looked-up U was NaN or negative; step ``k`` is not finished).
    n_events, n_record : int
        Rows written to the event and record buffers. The call returns early, between steps, when
        the event buffer could not take one more step's switches.
    """
    runs, N = gx.shape
    X = np.empty((lo.shape[1], runs))
    read = np.empty_like(X)
    n_events = 0
    n_record = 0
    factor = 1.0 - p
    for k in range(k0, k_stop):
        if n_events + runs > events.shape[0]:
            return k, RUNNING, n_events, n_record
        t = k * dt
        recording = rec >= 0 and running[rec]
        for i in range(runs):
            if not running[i]:
                continue
            hit = -1
            for j in range(N):
                a = start[j]
                _relative(px, py, pth, pv, gx, gy, gth, gw, i, j, X)
                if hit < 0 and in_box(X, i, target_lo[j], target_hi[j], periodic[j], span[j], tol[j]):
                    hit = j
                # U where the state is, the controls off the target's faces (off_faces)
                off_faces(X, i, band[j], linear, read, i)
                if linear:  # each table summed over its corners as grid_lookup does
                    u, w, acc = _linear_reads(U, turn, accel, a, X, read, i, lo[j], step[j], n[j],
                                              periodic[j])
                else:
                    u = U[a + nearest_index(X, i, lo[j], step[j], n[j], periodic[j])]
                    flat = a + nearest_index(read, i, lo[j], step[j], n[j], periodic[j])
                    w = turn[flat]
                    acc = accel[flat]
                if not u >= 0.0:  # NaN or negative
                    return k, BAD_TIMES, n_events, n_record
                times[i, j] = u
                turns[i, j] = w
                accels[i, j] = acc
            if hit >= 0:
                capture[i] = t
                captured_by[i] = hit
                running[i] = False
        if k == 0:
            for i in range(runs):
                best = 0
                for j in range(1, N):
                    if times[i, j] < times[i, best]:
                        best = j
                active[i] = best
                reference[i] = times[i, best]
        elif enabled:
            for i in range(runs):
                if not running[i]:
                    continue
                a = active[i]
                U_i = times[i, a]
                m = min(U_i, reference[i])
                # argmin over the others, the active one counted as +inf (ties: lowest index)
                best = 0
                U_j = math.inf if a == 0 else times[i, 0]
                for j in range(1, N):
                    other = math.inf if j == a else times[i, j]
                    if other < U_j:
                        best, U_j = j, other
                if m > 0 and U_j <= factor * m and reference[i] > threshold:
                    events[n_events, 0] = i
                    events[n_events, 1] = a
                    events[n_events, 2] = best
                    event_U[n_events, 0] = t
                    event_U[n_events, 1] = U_i
                    event_U[n_events, 2] = reference[i]
                    event_U[n_events, 3] = U_j
                    n_events += 1
                    active[i] = best
                    reference[i] = U_j
        if recording:
            record[n_record, 0] = t
            record[n_record, 1] = px[rec]
            record[n_record, 2] = py[rec]
            record[n_record, 3] = pth[rec]
            record[n_record, 4] = active[rec]
            for j in range(N):
                record[n_record, 5 + 2 * j] = gx[rec, j]
                record[n_record, 6 + 2 * j] = gy[rec, j]
                record_U[n_record, j] = times[rec, j]
            n_record += 1
        left = False
        for i in range(runs):
            if running[i]:
                left = True
                break
        if not left or k == steps:
            return k + 1, DONE, n_events, n_record
        for i in range(runs):
            for j in range(N):
                noise[i, j] = rng.standard_normal()
        for i in range(runs):
            if running[i]:
                _move(px, py, pth, pv, gx, gy, gth, gw, i, turns[i, active[i]],
                      accels[i, active[i]], noise, speed_lo, speed_hi, v_g, steering, dt)
    return k_stop, RUNNING, n_events, n_record
