"""Figures of a study: the switching/no-switching ratio per cell (ECDF), the benefit against p, and
the switch-count histograms; and the ratio they show."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from occtoolbox.core._io import new_figure, save_figure

#: The figures a study writes into its folder.
FIGURES = ("ratio_ecdf.png", "benefit_vs_p.png", "switch_histograms.png")


def draw_ratios(rows, cell: int | None = None) -> list[float]:
    """Switching mean time over no-switching mean time, per (cell, draw) with both modes captured."""
    pairs: dict[tuple, dict] = {}
    for row in rows:
        if cell is None or row["cell"] == cell:
            pairs.setdefault((row["cell"], row["draw"]), {})[row["mode"]] = row["mean_time"]
    return [m["switching"] / m["no_switching"] for m in pairs.values()
            if len(m) == 2 and all(v is not None and math.isfinite(v) for v in m.values())
            and m["no_switching"] > 0]


def _label(cell: dict) -> str:
    return ", ".join(f"{k.removeprefix('parameters.')}={v}" for k, v in cell.items()) or "base"


def _legend(ax, empty: str, show: bool = True) -> None:
    """A legend of the cells drawn (``show``: not too many for one); where none was, ``empty`` says
    why in the picture, not matplotlib's warning about an empty legend on stderr."""
    if not ax.get_legend_handles_labels()[0]:
        ax.text(0.5, 0.5, empty, transform=ax.transAxes, ha="center", va="center", fontsize=9)
    elif show:
        ax.legend(fontsize=7)


def draw_all(spec, rows: list[dict], out: Path) -> list[Path]:
    cells = spec.cells()
    paths = []
    fig, ax = new_figure(figsize=(6.5, 4.2))
    for i, cell in enumerate(cells):
        ratios = np.sort(draw_ratios(rows, i))
        if ratios.size:
            ax.step(ratios, np.arange(1, ratios.size + 1) / ratios.size, where="post",
                    label=_label(cell))
    ax.axvline(1.0, color="k", lw=0.8)
    ax.axvline(0.818, color="tab:red", lw=0.8, ls="--", label="paper (420.41 / 513.95)")
    ax.set_xlabel("mean time with switching / without, per draw")
    ax.set_ylabel("fraction of draws")
    ax.set_title(f"{spec.name}: {spec.draws} draws x {spec.runs} runs per cell")
    ax.grid(alpha=0.3)
    if len(cells) <= 12:
        ax.legend(fontsize=7)  # the paper's line is always labelled
    paths.append(save_figure(fig, out / FIGURES[0]))

    fig, ax = new_figure(figsize=(6.5, 4.2))
    others = sorted({tuple((k, v) for k, v in c.items() if k != "p") for c in cells})
    for other in others:
        members = [(i, c) for i, c in enumerate(cells)
                   if tuple((k, v) for k, v in c.items() if k != "p") == other]
        ps, med, lo, hi = [], [], [], []
        for i, c in members:
            ratios = draw_ratios(rows, i)
            if ratios:
                ps.append(c.get("p", spec.base.p))
                q25, q50, q75 = np.quantile(ratios, [0.25, 0.5, 0.75])
                med.append(1 - q50)
                lo.append(q50 - q25)
                hi.append(q75 - q50)
        if ps:
            ax.errorbar(ps, med, yerr=[lo, hi], marker="o", capsize=3,
                        label=_label(dict(other)) if other else "median, IQR")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("p")
    ax.set_ylabel("benefit: 1 - median ratio")
    ax.set_title("what switching buys, against p")
    ax.grid(alpha=0.3)
    _legend(ax, "no draw was captured in both modes")
    paths.append(save_figure(fig, out / FIGURES[1]))

    fig, ax = new_figure(figsize=(6.5, 4.2))
    width = 0.8 / max(1, len(cells))
    for i, cell in enumerate(cells):
        counts = [r["switch_counts"] for r in rows if r["cell"] == i and r["mode"] == "switching"]
        if not counts or not any(sum(c) for c in counts):
            continue
        total = np.zeros(max(len(c) for c in counts))
        for c in counts:
            total[:len(c)] += c
        ax.bar(np.arange(total.size) + i * width, total / total.sum(), width=width,
               label=_label(cell))
    ax.set_xlabel("switches per run")
    ax.set_ylabel("fraction of runs")
    ax.set_title("switch counts with switching")
    _legend(ax, "no run was simulated with switching", show=len(cells) <= 12)
    paths.append(save_figure(fig, out / FIGURES[2]))
    return paths
