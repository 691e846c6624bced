"""Option dataclasses of the solver kinds: frozen, validated, shared by every backend of a kind.

They live in the core, not with the backends, so that the problem, the controller and the command
line can build them without importing any solver (dependencies point one way: problem -> chain ->
solvers -> controller).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from occtoolbox.core.checks import boolean, choice, integer, real
from occtoolbox.errors import ArgumentError

ON_FAILURE = ("warn", "raise", "ignore")


@dataclass(frozen=True)
class SolveOptions:
    """Stopping rules and reporting for one solve.

    Parameters
    ----------
    tol : float
        HJB: bound on max |V - V*| (cost units). Kolmogorov: bound on max |U - U*| / max U*.
    max_iterations : int
        Sweeps (VI), policy updates (PI) or Krylov iterations (Kolmogorov).
    on_failure : {'warn', 'raise', 'ignore'}
        What a solve that did not converge does besides setting ``status``.
    progress : bool
        Show a progress line on stderr.
    check_every : int
        Value iteration computes the error bound every this many sweeps.
    rel_tol : float
        HJB solvers also stop once the bound is at most ``rel_tol * max |V|``. The default 0 makes
        ``tol`` the only criterion; the coarse-to-fine start uses a relative one, because its
        coarse grids need only give a good first policy, not an accurate value.
    callback : callable, optional
        ``callback(iteration, residual, bound)``, called once per iteration (VI: every
        ``check_every`` sweeps; PI: every policy update; Kolmogorov: every Krylov iteration, with
        ``bound=None``), whatever ``progress`` says. Use it to drive tqdm, rich or logging (see
        docs/getting-started.md). An exception it raises stops the solve and propagates.
    """

    tol: float = 1e-4
    max_iterations: int = 100_000
    on_failure: str = "warn"
    progress: bool = False
    check_every: int = 25
    rel_tol: float = 0.0
    callback: Callable[[int, float, float | None], object] | None = None

    def __post_init__(self) -> None:
        real("tol", self.tol, positive=True)
        integer("max_iterations", self.max_iterations, minimum=1)
        choice("on_failure", self.on_failure, ON_FAILURE)
        boolean("progress", self.progress)
        integer("check_every", self.check_every, minimum=1)
        if not 0 <= real("rel_tol", self.rel_tol) < 1:
            raise ArgumentError(f"rel_tol must be a number in [0, 1), got {self.rel_tol!r}")
        if self.callback is not None and not callable(self.callback):
            raise ArgumentError(f"callback must be callable as callback(iteration, residual, bound), "
                                f"got {type(self.callback).__name__}")

    def limit(self, value: np.ndarray, free: np.ndarray) -> float:
        """The error bound at which an HJB solve stops: ``max(tol, rel_tol * max |V|)``."""
        if self.rel_tol == 0 or not free.any():
            return self.tol
        return max(self.tol, self.rel_tol * float(np.max(np.abs(value[free]))))



@dataclass(frozen=True)
class MinTimeOptions:
    """Discretisation, guesses and IPOPT settings of the minimum-time solver.

    Parameters
    ----------
    intervals : int
        Shooting intervals (piecewise-constant control pieces).
    rk_steps : int
        RK4 steps per interval.
    horizon : float
        Length of the forward simulations that build the initial guesses.
    t_guess : float, optional
        Override the final-time guess of every initial guess.
    tol : float
        IPOPT tolerance.
    max_iter : int
        IPOPT iteration limit per guess.
    rollout : bool
        Add the rollout of the coarse sigma = 0 MCA policy to the guesses (and use its time to
        confirm the best value).
    rollout_states : int
        Grid states of that coarse problem (about; axes keep a node inside the target).
    agree : float
        Relative tolerance within which the rollout's time confirms the best value.
    same : float
        Relative tolerance within which two local optima count as one.
    sharpness : float
        ``kappa`` of the smooth box-avoid condition (larger: tighter to the box, stiffer).
    switch_fractions : tuple of float
        Switch times of the extreme-then-middle guesses, as fractions of the shortest guess time.
    """

    intervals: int = 80
    rk_steps: int = 4
    horizon: float = 1000.0
    t_guess: float | None = None
    tol: float = 1e-9
    max_iter: int = 3000
    rollout: bool = True
    rollout_states: int = 40_000
    agree: float = 0.02
    same: float = 1e-4
    sharpness: float = 200.0
    switch_fractions: tuple[float, ...] = (0.15, 0.4)

    def __post_init__(self) -> None:
        integer("intervals", self.intervals, minimum=2, maximum=100_000)
        integer("rk_steps", self.rk_steps, minimum=1, maximum=1000)
        real("horizon", self.horizon, positive=True)
        if self.t_guess is not None:
            real("t_guess", self.t_guess, positive=True)
        real("tol", self.tol, positive=True)
        integer("max_iter", self.max_iter, minimum=1)
        boolean("rollout", self.rollout)
        integer("rollout_states", self.rollout_states, minimum=8, maximum=10**8)
        for name in ("agree", "same"):
            if not 0 < real(name, getattr(self, name), positive=True) < 1:
                raise ArgumentError(f"{name} must lie in (0, 1), got {getattr(self, name)}")
        real("sharpness", self.sharpness, positive=True)
        object.__setattr__(self, "switch_fractions", tuple(self.switch_fractions))
        for frac in self.switch_fractions:
            if not 0 < real("switch_fractions", frac, positive=True) < 1:
                raise ArgumentError(f"switch_fractions must lie in (0, 1), got {frac}")
