"""A noisy double integrator: bring a mass to rest at the origin in minimum expected time.

``dx = v dt``, ``dv = u dt + sigma dw`` with ``u`` in {-1, 0, 1}; the target is a small box around
(x, v) = (0, 0). Without noise the answer is the classic bang-bang law with one switch on the curve
``x = -v |v| / 2``, and the minimum time has a closed form. With noise the policy is a thickened
version of that curve. References: the closed-loop Monte Carlo for U, and the closed form of the
sigma = 0 minimum time to the origin, for comparison.

Only x moves deterministically, so the upwind chain adds numerical diffusion |v| h / 2 to x that the
system does not have; the semi-Lagrangian chain (courant 3) does far less. U is the accurate
preset's: extrapolated from this grid and the grid with every step halved, computed beyond the
open edges. Measured with 2000 runs at the three states below, on the 321 x 321 quick grid: U
within -0.9% to -0.25% of the simulated time (5.0 s to solve); one grid's U (``bk = "kolmogorov"``,
0.9 s) was 1.3-2.1% above it, since the lookups read the policy off the target's faces, and
0.8-1.8% before that (2026-12-23). The full mode uses 641 x 641: 34 s and 2.6 GB, U +0.4% to
+1.1% from the flights (4000 runs).

    python docs/examples/double_integrator.py [--quick] [--out double_integrator.png]
"""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import occtoolbox as occt

if __package__ in (None, ""):
    from _common import check_states, cli
else:
    from ._common import check_states, cli

SIGMA = 0.2
STARTS = np.array([[0.6, 0.0], [-0.5, 0.4], [0.2, -0.8]]).T


def minimum_time(x: float, v: float) -> float:
    """Bang-bang minimum time to the origin for |u| <= 1 (point target)."""
    s = x + 0.5 * v * abs(v)  # which side of the switching curve
    if s > 0 or (s == 0 and v > 0):
        return v + 2.0 * np.sqrt(x + 0.5 * v * v)
    return -v + 2.0 * np.sqrt(-x + 0.5 * v * v)


def problem(quick: bool) -> occt.SegmentProblem:
    n = 321 if quick else 641
    return occt.problem_from_dict({
        "name": "noisy_double_integrator",
        "parameters": {"sigma": SIGMA},
        "axis": [{"name": "x", "lo": -1.5, "hi": 1.5, "n": n},
                 {"name": "v", "lo": -1.5, "hi": 1.5, "n": n}],
        "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}],
        "drift": {"x": "v", "v": "u"},
        "diffusion": {"v": "sigma"},
        "target": {"x": [-0.05, 0.05], "v": [-0.05, 0.05]},
        "costs": {"running": 1, "penalty": 0},
        "scheme": {"accuracy": "accurate", "courant": 3},
    })


def run(quick: bool = False, out=None) -> dict:
    prob = problem(quick)
    controller, hjb, bk = occt.solve_segment(prob)
    rows = check_states(controller, STARTS, runs=2000 if quick else 4000, dt=0.002, edges="reflect")
    for row, (x, v) in zip(rows, STARTS.T, strict=True):
        row["T_star_point_target"] = minimum_time(x, v)
    if out:
        plot(controller, rows, out)
    return {"states": prob.grid.size, "hjb": hjb.status, "bk": bk.status, "checks": rows}


def plot(controller, rows, out) -> None:
    grid = controller.grid
    x, v = (a.points for a in grid.axes)
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    U = controller.time_grid.reshape(grid.shape).T
    c = axes[0].contourf(x, v, U, levels=20, cmap="viridis")
    fig.colorbar(c, ax=axes[0], label="expected time U")
    policy = controller.u_values.reshape(grid.shape).T
    axes[1].pcolormesh(x, v, policy, cmap="coolwarm", shading="auto")
    curve = np.linspace(-1.5, 1.5, 200)
    for ax in axes:
        ax.plot(-curve * np.abs(curve) / 2, curve, "k--", lw=1, label="switching curve (sigma = 0)")
        ax.set_xlabel("x")
        ax.set_ylabel("v")
        ax.set_xlim(-1.5, 1.5)
        ax.set_ylim(-1.5, 1.5)
    axes[1].set_title("policy u (red +1, blue -1)")
    axes[1].legend(loc="lower left", fontsize=8)
    row = rows[0]
    axes[0].set_title(f"U(0.6, 0) = {row['U']:.3f}, simulated {row['mc_mean']:.3f}, "
                      f"T* = {row['T_star_point_target']:.3f}")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    cli(run, __doc__.splitlines()[0], "double_integrator.png")
