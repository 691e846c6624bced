"""One result type for every solver, in the manner of scipy's OptimizeResult."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from occtoolbox.core._html import html_table

CONVERGED = "converged"
MAX_ITERATIONS = "max_iterations"
FAILED = "failed"
#: A minimum-time value that no second guess or rollout confirms: maybe a local optimum.
UNCERTAIN = "uncertain"


@dataclass(frozen=True, repr=False)
class SolveResult:
    """Outcome of a solver run.

    Attributes
    ----------
    method : str
        Registry name of the solver.
    value : ndarray
        V (HJB) or U (Kolmogorov) on the grid, flat; T* for minimum-time solvers.
    policy : ndarray or None
        Index into the control set per grid state.
    iterations : int
        Sweeps, policy updates or Krylov iterations, as the method defines them.
    residual : float
        Final residual in cost per unit time (max over states of the generator residual).
    error_bound : float or None
        A bound on max |value - exact discrete solution| where one is available.
    seconds : float
    status : str
        ``'converged'``, ``'max_iterations'``, ``'failed'``, or ``'uncertain'`` (a minimum time that may
        be a local optimum).
    message : str
        What happened and, if it did not converge, what to do.
    info : mapping
        Method-specific extras (inner iterations, trajectories, ...).
    """

    method: str
    value: np.ndarray
    policy: np.ndarray | None
    iterations: int
    residual: float
    seconds: float
    status: str
    message: str
    error_bound: float | None = None
    info: Mapping = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.status == CONVERGED

    def summary(self) -> dict:
        """The JSON fields reported by the CLI."""
        fields = {
            "method": self.method,
            "iterations": int(self.iterations),
            "residual": float(self.residual),
            "seconds": round(float(self.seconds), 4),
        }
        # states where a backend knows its number is less accurate (kolmogorov-richardson)
        if "uncertain_states" in self.info:
            fields["uncertain_states"] = int(self.info["uncertain_states"])
        # the open edges found from the policy where the margins are derived (occtoolbox.chains.edges)
        for key in ("edges", "bk_margin", "unbounded_edges"):
            if key in self.info:
                fields[key] = self.info[key]
        return fields

    def __repr__(self) -> str:
        lines = [
            f"  method: {self.method}",
            f"  status: {self.status}",
            f" message: {self.message}",
            f"iterations: {self.iterations}",
            f"residual: {self.residual:.3e}",
            f"error_bound: {'n/a' if self.error_bound is None else f'{self.error_bound:.3e}'}",
            f" seconds: {self.seconds:.3f}",
            f"   value: array{np.shape(self.value)} "
            f"[{np.nanmin(self.value):.6g}, {np.nanmax(self.value):.6g}]"
            if np.size(self.value) else "   value: empty",
        ]
        if self.policy is not None:
            lines.append(f"  policy: array{np.shape(self.policy)}")
        return "SolveResult(\n" + "\n".join("  " + ln for ln in lines) + "\n)"

    def _repr_html_(self) -> str:
        value = (f"array{np.shape(self.value)} in [{np.nanmin(self.value):.6g}, "
                 f"{np.nanmax(self.value):.6g}]" if np.size(self.value) else "empty")
        return html_table(f"SolveResult: {self.method}", [
            ("status", self.status), ("message", self.message), ("iterations", self.iterations),
            ("residual", f"{self.residual:.3e}"),
            ("error bound", "n/a" if self.error_bound is None else f"{self.error_bound:.3e}"),
            ("seconds", f"{self.seconds:.3f}"), ("value", value)])
