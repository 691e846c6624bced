"""The SwitchingSupervisor of Theorem 1: Markov-inequality switching among segment controllers.

Only each controller's expected time U_i(x) (and, for acting, u_i(x)) is needed; the supervisor never
calls a solver. It is vectorised over independent runs: arrays have shape ``(runs, N)`` for N
controllers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .checks import boolean, probability, real
from .errors import ArgumentError, DimensionError


def switch_bound(u0: float, threshold: float, p: float) -> int:
    """Theorem 1(b), eq. (9): ``s^b = 1 + ceil(ln(U_threshold / U(0)) / ln(1 - p))``.

    If ``U(0) <= threshold`` switching never starts and the bound is 0.
    """
    _check_p(p)
    u0 = real("U(0)", u0, positive=True)
    threshold = real("threshold", threshold, positive=True)
    if u0 <= threshold:
        return 0
    return 1 + math.ceil(math.log(threshold / u0) / math.log(1.0 - p))


def conservative_switch_bound(u_min: float, u_max: float, p: float) -> int:
    """The conservative bound of Fig. 3, eq. (9) with U(0) = max U and threshold = min U > 0."""
    u_min = real("u_min", u_min, positive=True)
    u_max = real("u_max", u_max, positive=True)
    if u_min > u_max:
        raise ArgumentError(f"u_min = {u_min:g} exceeds u_max = {u_max:g}; the arguments are "
                            "(u_min, u_max, p): did you swap them?")
    return switch_bound(u_max, u_min, p)


def _check_p(p: float) -> None:
    probability("switching level p", p)


@dataclass
class SwitchLog:
    """Every switch of every run: time, run, from, to, U_i(t), U(tau^s) before, U_j(t)."""

    p: float
    initial_active: np.ndarray
    initial_u: np.ndarray
    times: list = field(default_factory=list)
    runs: list = field(default_factory=list)
    from_index: list = field(default_factory=list)
    to_index: list = field(default_factory=list)
    u_from: list = field(default_factory=list)
    u_reference: list = field(default_factory=list)
    u_to: list = field(default_factory=list)

    def record(self, t, runs, i, j, u_i, u_ref, u_j) -> None:
        n = len(runs)
        self.times.extend([t] * n)
        for dst, src in ((self.runs, runs), (self.from_index, i), (self.to_index, j),
                         (self.u_from, u_i), (self.u_reference, u_ref), (self.u_to, u_j)):
            dst.extend(np.asarray(src).tolist())

    def events(self, run: int) -> list[dict]:
        """The switches of one run, in order."""
        keys = ("times", "from_index", "to_index", "u_from", "u_reference", "u_to")
        return [
            {k: getattr(self, k)[e] for k in keys}
            for e in range(len(self.runs)) if self.runs[e] == run
        ]

    def counts(self, runs: int) -> np.ndarray:
        return np.bincount(np.asarray(self.runs, dtype=np.int64), minlength=runs)

    def theorem_a_holds(self, runs: int, slack: float = 1e-12) -> np.ndarray:
        """Per run: ``U(tau^s) <= (1 - p)^s U(0)`` at every switch s (Theorem 1(a))."""
        ok = np.ones(runs, dtype=bool)
        count = np.zeros(runs, dtype=np.int64)
        for r, u in zip(self.runs, self.u_to, strict=True):
            count[r] += 1
            bound = (1.0 - self.p) ** count[r] * self.initial_u[r]
            ok[r] &= u <= bound * (1 + slack) + slack
        return ok


class SwitchingSupervisor:
    """Switch among controllers by rule (8) of Theorem 1.

    From active ``i``, switch to ``j`` at the first time ``t > tau^s`` with
    ``(min(U_i(t), U_i(tau^s)) - U_j(t)) / min(U_i(t), U_i(tau^s)) >= p``. When several ``j``
    qualify the one with the smallest ``U_j(t)`` is chosen: it qualifies whenever any does and gives
    the largest guaranteed probability in (10). Ties go to the lowest index. The initial active
    controller is ``argmin_i U_i(0)``.

    Parameters
    ----------
    p : float in (0, 1)
    threshold : float, optional
        Switching stops once ``U(tau^s) <= threshold`` (Theorem 1(b)).
    enabled : bool
        ``False`` keeps the initial controller throughout (the paper's "no switching").
    """

    def __init__(self, p: float = 0.05, threshold: float | None = None, enabled: bool = True):
        self.p = probability("switching level p", p)
        self.threshold = None if threshold is None else real("threshold", threshold, positive=True)
        self.enabled = boolean("enabled", enabled)
        self.active: np.ndarray | None = None
        self.reference: np.ndarray | None = None
        self.log: SwitchLog | None = None
        self.n_controllers = 0

    @staticmethod
    def _check(u: np.ndarray, shape: tuple[int, int] | None) -> np.ndarray:
        try:
            u = np.asarray(u, dtype=float)
        except (TypeError, ValueError):
            raise ArgumentError("expected times U must be an array of numbers, shape (runs, N)") \
                from None
        if u.ndim == 1:
            u = u[None, :]
        if u.ndim != 2 or u.shape[1] == 0:
            raise DimensionError(f"U must have shape (runs, N) with N >= 1 controllers, got {u.shape}")
        if shape is not None and u.shape != shape:
            raise DimensionError(f"U has shape {u.shape}, expected {shape} as at start()")
        if np.isnan(u).any() or (u < 0).any():
            raise ArgumentError("expected times U must be >= 0 (and not NaN)")
        return u

    def start(self, u0) -> np.ndarray:
        """Begin: the active controller of each run is ``argmin_i U_i(0)``."""
        u0 = self._check(u0, None)
        self.n_controllers = u0.shape[1]
        self.active = np.argmin(u0, axis=1)
        self.reference = u0[np.arange(u0.shape[0]), self.active]
        self.log = SwitchLog(self.p, self.active.copy(), self.reference.copy())
        return self.active

    def update(self, t: float, u, running=None) -> np.ndarray:
        """Apply rule (8) at time ``t`` (after start) to runs where ``running`` is True."""
        if self.active is None:
            raise ArgumentError("call start() before update()")
        t = real("t", t)
        u = self._check(u, (self.active.shape[0], self.n_controllers))
        if running is not None:
            running = np.asarray(running)
            if running.shape != (u.shape[0],) or running.dtype != bool:
                raise DimensionError(f"running must be a boolean mask of shape ({u.shape[0]},), got "
                                     f"{running.dtype}{running.shape}")
        if not self.enabled:
            return self.active
        rows = np.arange(u.shape[0])
        u_i = u[rows, self.active]
        m = np.minimum(u_i, self.reference)
        others = u.copy()
        others[rows, self.active] = np.inf
        j = np.argmin(others, axis=1)
        u_j = others[rows, j]
        switch = (m > 0) & (u_j <= (1.0 - self.p) * m)
        if self.threshold is not None:
            switch &= self.reference > self.threshold
        if running is not None:
            switch &= running
        if switch.any():
            idx = np.flatnonzero(switch)
            self.log.record(t, idx, self.active[idx], j[idx], u_i[idx], self.reference[idx],
                            u_j[idx])
            self.active[idx] = j[idx]
            self.reference[idx] = u_j[idx]
        return self.active
