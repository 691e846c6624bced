"""Numba kernels of the intercept simulator: relative state, lookups and capture test per step."""

from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

TWO_PI = 2.0 * math.pi


@njit(cache=True, inline="always")
def _wrap(a):
    return (a + math.pi) % TWO_PI - math.pi


@njit(cache=True)
def _lookup(values, x0, x1, x2, lo, step, n, periodic, linear):
    """Nearest or trilinear lookup on a 3-axis grid (bounded axes clipped, periodic wrapped)."""
    xs = (x0, x1, x2)
    if not linear:
        flat = 0
        for d in range(3):
            t = (xs[d] - lo[d]) / step[d]
            if periodic[d]:
                k = int(np.rint(t)) % n[d]
            else:
                k = min(max(int(np.rint(t)), 0), n[d] - 1)
            flat = flat * n[d] + k
        return values[flat]
    k0 = np.empty(3, np.int64)
    w = np.empty(3)
    for d in range(3):
        t = (xs[d] - lo[d]) / step[d]
        if periodic[d]:
            t = t % n[d]
            k = int(math.floor(t))
        else:
            t = min(max(t, 0.0), n[d] - 1.0)
            k = min(int(math.floor(t)), n[d] - 2)
        k0[d] = k
        w[d] = t - k
    acc = 0.0
    for corner in range(8):
        weight = 1.0
        flat = 0
        for d in range(3):
            bit = (corner >> d) & 1
            k = k0[d] + bit
            if periodic[d]:
                k = k % n[d]
            flat = flat * n[d] + k
            weight *= w[d] if bit else 1.0 - w[d]
        acc += weight * values[flat]
    return acc


@njit(cache=True, parallel=True)
def observe(px, py, pth, gx, gy, gth, lo, step, n, periodic, U, u, target_lo, target_hi,
            target_periodic, tol, linear, running, U_out, u_out, inside_out):
    """Relative state (19)-(21) of every (run, vehicle), its U and u, and whether it is in the target.

    The target test uses the unclipped state; lookups clip r at the grid's upper bound. This is the
    compiled form of :func:`occtoolbox.intercept.relative_state`, ``Box.contains`` and the
    controller's lookups; tests/test_intercept.py checks that they agree.
    """
    runs, N = gx.shape
    for i in prange(runs):
        if not running[i]:
            continue
        for j in range(N):
            dx = gx[i, j] - px[i]
            dy = gy[i, j] - py[i]
            r = math.hypot(dx, dy)
            phi = _wrap(math.atan2(dy, dx) - pth[i])
            alpha = _wrap(gth[i, j] - pth[i])
            xs = (r, phi, alpha)
            inside = True
            for d in range(3):
                if target_periodic[d]:
                    off = (xs[d] - target_lo[d]) % TWO_PI
                    ok = off <= target_hi[d] - target_lo[d] + tol[d] or off >= TWO_PI - tol[d]
                else:
                    ok = target_lo[d] - tol[d] <= xs[d] <= target_hi[d] + tol[d]
                if not ok:
                    inside = False
                    break
            inside_out[i, j] = inside
            U_out[i, j] = _lookup(U, r, phi, alpha, lo, step, n, periodic, linear)
            u_out[i, j] = _lookup(u, r, phi, alpha, lo, step, n, periodic, linear)


@njit(cache=True, parallel=True)
def advance(px, py, pth, gx, gy, gth, u, noise, running, v_a, v_g, sigma_sqrt_dt, dt):
    """One explicit Euler step of the pursuer (1)-(3) and the ground vehicles (4)-(6)."""
    runs, N = gx.shape
    for i in prange(runs):
        if not running[i]:
            continue
        c, s = math.cos(pth[i]), math.sin(pth[i])
        px[i] += v_a * c * dt
        py[i] += v_a * s * dt
        pth[i] += u[i] * dt
        for j in range(N):
            gx[i, j] += v_g * math.cos(gth[i, j]) * dt
            gy[i, j] += v_g * math.sin(gth[i, j]) * dt
            gth[i, j] += sigma_sqrt_dt * noise[i, j]
