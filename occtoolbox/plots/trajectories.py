"""Matplotlib figures of the generic tools (the paper's own figures are in occtoolbox.intercept)."""

from __future__ import annotations

from pathlib import Path

from occtoolbox.core._io import new_figure, save_figure


def mintime_plot(problem, result, path: Path) -> Path:
    """State components and control of a minimum-time trajectory, against time."""
    tr = result.info["trajectory"]
    n = problem.grid.ndim
    fig, axes = new_figure(n + 1, 1, figsize=(6, 1.8 * (n + 1)), sharex=True)
    for d, axis in enumerate(problem.grid.axes):
        axes[d].plot(tr["t"], axis.to_display(tr["x"][d]), color="tab:blue")
        axes[d].set_ylabel(f"{axis.name}{' [' + axis.units + ']' if axis.units else ''}")
        axes[d].grid(alpha=0.3)
    for c, name in enumerate(problem.controls.names):
        axes[n].step(tr["t"][:-1], tr["u"][c], where="post", label=name)
    axes[n].set_ylabel("control")
    axes[n].set_xlabel("t")
    axes[n].grid(alpha=0.3)
    label = "T*" if result.success else f"T ({result.status})"
    axes[0].set_title(f"{problem.name}: {label} = {float(result.value):.4g}")
    return save_figure(fig, path)
