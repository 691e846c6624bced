"""The SwitchingSupervisor of Theorem 1: Markov-inequality switching among segment controllers.

Only each controller's expected time U_i(x) (and, for acting, its control) is needed; the supervisor never
calls a solver. It is vectorised over independent runs: arrays have shape ``(runs, N)`` for N
controllers.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from occtoolbox.core.checks import boolean, real
from occtoolbox.errors import ArgumentError, DimensionError
from occtoolbox.supervision.bounds import check_p, conservative_switch_bound, renamed_keywords, switch_bound

__all__ = ["SwitchLog", "SwitchingSupervisor", "conservative_switch_bound", "switch_bound"]


#: What a supervisor says of a NaN or negative expected time (the compiled simulator says the same).
BAD_TIMES_MESSAGE = "expected times U must be >= 0 (and not NaN)"

#: Old names of SwitchLog's expected-time fields, kept as deprecated read-only aliases.
_OLD_LOG_NAMES = {"initial_u": "U_initial", "u_from": "U_from", "u_reference": "U_reference",
                  "u_to": "U_to"}


@dataclass(repr=False)
class SwitchLog:
    """Every switch of every run: time, run, from, to, U_i(t), U(tau^s) before, U_j(t).

    ``times`` are the switch times; every other ``U_*`` field is an expected time to the target.
    """

    p: float
    initial_active: np.ndarray
    U_initial: np.ndarray
    times: list = field(default_factory=list)
    runs: list = field(default_factory=list)
    from_index: list = field(default_factory=list)
    to_index: list = field(default_factory=list)
    U_from: list = field(default_factory=list)
    U_reference: list = field(default_factory=list)
    U_to: list = field(default_factory=list)

    def __getattr__(self, name):
        if name in _OLD_LOG_NAMES:
            warnings.warn(f"SwitchLog.{name} is now SwitchLog.{_OLD_LOG_NAMES[name]}",
                          DeprecationWarning, stacklevel=2)
            return getattr(self, _OLD_LOG_NAMES[name])
        raise AttributeError(f"'SwitchLog' object has no attribute {name!r}")

    def __repr__(self) -> str:
        runs = len(self.initial_active)
        return (f"SwitchLog({len(self.runs):,} switches in {runs:,} runs, p={self.p:g}, "
                f"max {int(self.counts(runs).max()) if runs else 0} per run)")

    def record(self, t, runs, i, j, U_i, U_ref, U_j) -> None:
        """Switches of several runs at one time ``t``."""
        self.extend(np.full(len(runs), t), runs, i, j, U_i, U_ref, U_j)

    def extend(self, t, runs, i, j, U_i, U_ref, U_j) -> None:
        """Switches in the order they happened, one entry of each array per switch."""
        for dst, src in ((self.times, t), (self.runs, runs), (self.from_index, i),
                         (self.to_index, j), (self.U_from, U_i), (self.U_reference, U_ref),
                         (self.U_to, U_j)):
            dst.extend(np.asarray(src).tolist())

    def events(self, run: int) -> list[dict]:
        """The switches of one run, in order."""
        keys = ("times", "from_index", "to_index", "U_from", "U_reference", "U_to")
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
        for r, U in zip(self.runs, self.U_to, strict=True):
            count[r] += 1
            bound = (1.0 - self.p) ** count[r] * self.U_initial[r]
            ok[r] &= U <= bound * (1 + slack) + slack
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
        self.p = check_p(p)
        self.threshold = None if threshold is None else real("threshold", threshold, positive=True)
        self.enabled = boolean("enabled", enabled)
        self.active: np.ndarray | None = None
        self.reference: np.ndarray | None = None
        self.log: SwitchLog | None = None
        self.n_controllers = 0

    def __repr__(self) -> str:
        state = ("not started" if self.active is None else
                 f"{self.active.shape[0]:,} runs over {self.n_controllers} controllers, "
                 f"{len(self.log.runs):,} switches so far")
        threshold = "" if self.threshold is None else f", threshold={self.threshold:g}"
        return (f"SwitchingSupervisor(p={self.p:g}{threshold}, "
                f"{'enabled' if self.enabled else 'disabled'}; {state})")

    @staticmethod
    def _check(times, shape: tuple[int, int] | None) -> np.ndarray:
        try:
            times = np.asarray(times, dtype=float)
        except (TypeError, ValueError):
            raise ArgumentError("expected times U must be an array of numbers, shape (runs, N)") \
                from None
        if times.ndim == 1:
            times = times[None, :]
        if times.ndim != 2 or times.shape[1] == 0:
            raise DimensionError(f"U must have shape (runs, N) with N >= 1 controllers, got "
                                 f"{times.shape}")
        if shape is not None and times.shape != shape:
            raise DimensionError(f"U has shape {times.shape}, expected {shape} as at start()")
        if np.isnan(times).any() or (times < 0).any():
            raise ArgumentError(BAD_TIMES_MESSAGE)
        return times

    @renamed_keywords(u0="times")
    def start(self, times) -> np.ndarray:
        """Begin: the active controller of each run is ``argmin_i U_i(0)``.

        ``times`` holds every controller's expected time U_i(x(0)), shape ``(runs, N)``.
        """
        times = self._check(times, None)
        self.n_controllers = times.shape[1]
        self.active = np.argmin(times, axis=1)
        self.reference = times[np.arange(times.shape[0]), self.active]
        self.log = SwitchLog(self.p, self.active.copy(), self.reference.copy())
        return self.active

    @renamed_keywords(u="times")
    def update(self, t: float, times, running=None) -> np.ndarray:
        """Apply rule (8) at time ``t`` (after start) to runs where ``running`` is True.

        ``times`` holds every controller's expected time U_i(x(t)), shape ``(runs, N)``.
        """
        if self.active is None:
            raise ArgumentError("call start() before update()")
        t = real("t", t)
        times = self._check(times, (self.active.shape[0], self.n_controllers))
        if running is not None:
            running = np.asarray(running)
            if running.shape != (times.shape[0],) or running.dtype != bool:
                raise DimensionError(f"running must be a boolean mask of shape ({times.shape[0]},), "
                                     f"got {running.dtype}{running.shape}")
        if not self.enabled:
            return self.active
        rows = np.arange(times.shape[0])
        U_i = times[rows, self.active]
        m = np.minimum(U_i, self.reference)
        others = times.copy()
        others[rows, self.active] = np.inf
        j = np.argmin(others, axis=1)
        U_j = others[rows, j]
        switch = (m > 0) & (U_j <= (1.0 - self.p) * m)
        if self.threshold is not None:
            switch &= self.reference > self.threshold
        if running is not None:
            switch &= running
        if switch.any():
            idx = np.flatnonzero(switch)
            self.log.record(t, idx, self.active[idx], j[idx], U_i[idx], self.reference[idx],
                            U_j[idx])
            self.active[idx] = j[idx]
            self.reference[idx] = U_j[idx]
        return self.active
