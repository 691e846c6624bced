"""Matplotlib figures of the paper's section 4 (Figs. 3-6), written as PNG files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from occtoolbox.core._io import new_figure, save_figure
from occtoolbox.supervision.bounds import conservative_switch_bound

from .simulate import SimulationResult, histogram_ci

COLOURS = ["tab:red", "tab:green", "tab:cyan", "black", "tab:purple", "tab:orange", "tab:brown"]


def fig3_switch_bound(U_min: float, U_max: float, path: Path) -> Path:
    p = np.linspace(0.01, 0.5, 100)
    bound = [conservative_switch_bound(U_min, U_max, float(q)) for q in p]
    fig, ax = new_figure(figsize=(5, 3.5))
    ax.plot(p, bound, color="tab:blue")
    b05 = conservative_switch_bound(U_min, U_max, 0.05)
    ax.plot([0.05], [b05], "o", color="tab:red")
    ax.annotate(f"p = 0.05: {b05}", (0.05, b05), textcoords="offset points", xytext=(10, 5))
    ax.set_xlabel("p")
    ax.set_ylabel(r"$\bar s^b$")
    ax.set_title(f"Conservative switch bound (U in [{U_min:.1f}, {U_max:.1f}])")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def fig4_trajectories(record: dict, path: Path) -> Path:
    pursuer = record["pursuer"]
    vehicles = record["vehicles"]  # (T, N, 2)
    fig, ax = new_figure(figsize=(6, 6))
    ax.plot(pursuer[:, 0], pursuer[:, 1], color="tab:blue", lw=2, label="A (pursuer)")
    for i in range(vehicles.shape[1]):
        c = COLOURS[i % len(COLOURS)]
        ax.plot(vehicles[:, i, 0], vehicles[:, i, 1], color=c, lw=1, label=f"G{i + 1}")
        ax.plot(vehicles[0, i, 0], vehicles[0, i, 1], "o", color=c, ms=4)
    t = record["t"]
    for n, event in enumerate(record["switches"]):
        k = int(np.searchsorted(t, event["times"]))
        ax.plot(pursuer[k, 0], pursuer[k, 1], "kx", ms=9, mew=2)
        ax.annotate(f"t={event['times']:g}: G{event['from_index'] + 1}→G{event['to_index'] + 1}",
                    (pursuer[k, 0], pursuer[k, 1]), textcoords="offset points",
                    xytext=(6, 6 + 12 * n), fontsize=8)
    ax.plot(pursuer[0, 0], pursuer[0, 1], "s", color="tab:blue")
    ax.set_aspect("equal")
    ax.set_title(f"One realisation: {_ending(record)} (x: switches)")
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def _ending(record: dict) -> str:
    t = record["t"][-1]
    return f"capture at t = {t:g}" if record.get("captured", True) else f"not captured by t = {t:g}"


def fig5_expected_times(record: dict, path: Path) -> Path:
    t, active, U = record["t"], record["active"], record["U"]
    fig, (a1, a2) = new_figure(2, 1, figsize=(7, 6), sharex=True)
    a1.step(t, active + 1, where="post", color="tab:blue")
    a1.set_ylabel("active segment i")
    a1.set_yticks(range(1, U.shape[1] + 1))
    for event in record["switches"]:
        for ax in (a1, a2):
            ax.axvline(event["times"], ls="--", color="gray", lw=0.8)
    for i in range(U.shape[1]):
        a2.plot(t, U[:, i], color=COLOURS[i % len(COLOURS)], lw=1, label=f"$U_{i + 1}$")
    a2.plot(t, U[np.arange(len(t)), active], color="tab:blue", lw=3, alpha=0.5, label="active")
    a2.set_xlabel("t")
    a2.set_ylabel("expected time $U_i(t)$")
    a2.legend(fontsize=8, ncol=3)
    a1.set_title(f"Active segment and expected times, {_ending(record)}")
    return _save(fig, path)


def fig6_histogram(result: SimulationResult, path: Path) -> Path:
    counts = result.switch_histogram()
    n = int(result.captured.sum())
    fig, ax = new_figure(figsize=(6, 3.5))
    ax.set_xlabel("number of switches")
    ax.set_ylabel("empirical probability")
    if n == 0:  # nothing to count: say so on the figure rather than fail
        ax.text(0.5, 0.5, f"no run of {result.capture_time.size} was captured by t = "
                f"{result.max_time:g}", ha="center", va="center", transform=ax.transAxes)
        ax.set_title("Switch counts: no captured run")
        return _save(fig, path)
    freq = counts / n
    lo, hi = histogram_ci(counts, n)
    k = np.arange(counts.size)
    ax.bar(k, freq, color="tab:blue", alpha=0.7)
    ax.errorbar(k, freq, yerr=[freq - lo, hi - freq], fmt="none", ecolor="black", capsize=3)
    ax.set_xticks(k)
    ax.set_title(f"Switch counts over {n} captured runs (95% Wilson CIs)")
    return _save(fig, path)


_save = save_figure
