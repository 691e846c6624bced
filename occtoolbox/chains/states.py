"""What a grid state is to a chain (interior, target or avoid), and how messages name a state."""

from __future__ import annotations

import numpy as np

from occtoolbox.definition.problem import SegmentProblem

INTERIOR, TARGET, AVOID = 0, 1, 2

__all__ = ["AVOID", "INTERIOR", "TARGET", "ByStatus", "describe_state"]


class ByStatus:
    """What a chain knows from its states' status alone (``status``, ``penalty``): both storages'
    chains have it."""

    status: np.ndarray
    penalty: float

    @property
    def n_states(self) -> int:
        return self.status.shape[0]

    def boundary_values(self, hjb: bool = True) -> np.ndarray:
        """Values held fixed: 0 on the target and, for the HJB, ``M`` on the avoid set."""
        values = np.zeros(self.n_states)
        if hjb:
            values[self.status == AVOID] = self.penalty
        return values

    def free_mask(self, hjb: bool = True) -> np.ndarray:
        """States that are unknowns: interior (HJB), or everything but the target (Kolmogorov)."""
        return self.status == INTERIOR if hjb else self.status != TARGET


def describe_state(problem: SegmentProblem, s: int) -> str:
    """State ``s`` in the file's units, for messages (without building every coordinate)."""
    x = problem.grid.coordinates_of(np.array([s]))[:, 0]
    parts = []
    for axis, value in zip(problem.grid.axes, x, strict=True):
        shown = float(axis.to_display(value))
        parts.append(f"{axis.name}={shown:.6g}{(' ' + axis.units) if axis.units else ''}")
    return ", ".join(parts)
