"""Numba kernels of the intercept simulator: relative state, lookups and capture test per step."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from occtoolbox.table_kernels import grid_lookup, in_box

TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def _wrap(a):
    return (a + math.pi) % TWO_PI - math.pi


@njit(cache=True, parallel=True)
def observe(px, py, pth, gx, gy, gth, start, size, lo, step, n, periodic, U, turn, target_lo,
            target_hi, span, tol, linear, running, U_out, turn_out, inside_out):
    """Relative state (19)-(21) of every (run, vehicle), its U and turn rate, and whether it is in the target.

    Vehicle ``j`` reads its own controller: the tables ``U`` and ``turn`` hold every controller's flat
    table end to end, vehicle ``j``'s at ``[start[j], start[j] + size[j])``, and row ``j`` of the
    grid and target arrays (``lo``, ``step``, ``n``, ``periodic``, ``target_lo``, ``target_hi``,
    ``span``, ``tol``) describes it. Vehicles sharing a controller share its table.

    The target test uses the unclipped state; lookups clip r at the grid's upper bound. This is the
    compiled form of :func:`occtoolbox.intercept.relative_state`, ``Box.contains`` and the
    controller's lookups; tests/test_intercept.py checks that they agree.
    """
    runs, N = gx.shape
    X = np.empty((3, runs))
    for j in range(N):
        # this vehicle's table and grid, taken once: views inside the parallel loop cost more
        # (atomic reference counts) than the lookups
        U_j, turn_j = U[start[j]:start[j] + size[j]], turn[start[j]:start[j] + size[j]]
        lo_j, step_j, n_j, periodic_j = lo[j], step[j], n[j], periodic[j]
        t_lo, t_hi, span_j, tol_j = target_lo[j], target_hi[j], span[j], tol[j]
        for i in prange(runs):
            if not running[i]:
                continue
            dx = gx[i, j] - px[i]
            dy = gy[i, j] - py[i]
            X[0, i] = math.hypot(dx, dy)
            X[1, i] = _wrap(math.atan2(dy, dx) - pth[i])
            X[2, i] = _wrap(gth[i, j] - pth[i])
            inside_out[i, j] = in_box(X, i, t_lo, t_hi, periodic_j, span_j, tol_j)
            U_out[i, j] = grid_lookup(U_j, X, i, lo_j, step_j, n_j, periodic_j, linear)
            turn_out[i, j] = grid_lookup(turn_j, X, i, lo_j, step_j, n_j, periodic_j, linear)


@njit(cache=True, parallel=True)
def advance(px, py, pth, gx, gy, gth, turn, noise, running, v_a, v_g, sigma_sqrt_dt, dt):
    """One explicit Euler step of the pursuer (1)-(3) and the ground vehicles (4)-(6).

    ``v_g`` and ``sigma_sqrt_dt`` hold one value per vehicle: each moves with its own problem's
    speed and heading noise.
    """
    runs, N = gx.shape
    for i in prange(runs):
        if not running[i]:
            continue
        c, s = math.cos(pth[i]), math.sin(pth[i])
        px[i] += v_a * c * dt
        py[i] += v_a * s * dt
        pth[i] += turn[i] * dt
        for j in range(N):
            gx[i, j] += v_g[j] * math.cos(gth[i, j]) * dt
            gy[i, j] += v_g[j] * math.sin(gth[i, j]) * dt
            gth[i, j] += sigma_sqrt_dt[j] * noise[i, j]
