"""Zermelo's problem with diffusion: cross a river with a current to a dock on the far bank.

The boat moves at speed 1 with heading ``theta`` (16 headings); the river flows along +y with the
parabolic profile ``c(x) = 4 c_max x (W - x) / W^2``, fastest in mid-stream, and turbulence adds
noise ``sigma`` to both coordinates. The banks x = 0 and x = W reflect the boat. The dock is a short
stretch of the far bank directly across from the start, so the boat has to head upstream to fight
the current. The closed-loop Monte Carlo of the controller checks its expected time U.

The grid step is 0.125 (0.0625 in full mode): the cell Peclet number |b| h / sigma^2 is then 1.4,
and the upwind chain's numerical diffusion is smaller than the turbulence. At h = 0.25 (Peclet 2.8)
U came out 3-9% below the simulated times; at 0.125 within 0.5%.

    python docs/examples/zermelo_river.py [--quick] [--out zermelo_river.png]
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

WIDTH, C_MAX, SIGMA = 10.0, 0.8, 0.3


def problem(quick: bool) -> occt.SegmentProblem:
    step = 0.125 if quick else 0.0625
    return occt.problem_from_dict({
        "name": "zermelo_river",
        "parameters": {"W": WIDTH, "c_max": C_MAX, "sigma": SIGMA},
        "axis": [{"name": "x", "lo": 0.0, "hi": WIDTH, "step": step},
                 {"name": "y", "lo": -6.0, "hi": 10.0, "step": step}],
        "control": [{"name": "theta", "lo": -180.0 * np.pi / 180, "hi": 157.5 * np.pi / 180,
                     "n": 16, "periodic": True}],
        "drift": {"x": "cos(theta)", "y": "4*c_max*x*(W - x)/W**2 + sin(theta)"},
        "diffusion": {"x": "sigma", "y": "sigma"},
        "target": {"x": [WIDTH - 0.5, WIDTH], "y": [-0.5, 0.5]},
        "costs": {"running": 1, "penalty": 0},
    })


def run(quick: bool = False, out=None) -> dict:
    prob = problem(quick)
    controller, hjb, bk = occt.solve_segment(prob)
    starts = np.array([[0.5, 0.0], [0.5, -4.0], [5.0, 3.0]]).T
    # nearest lookup, as the figures were made (a periodic heading may also be looked up linearly)
    rows = check_states(controller, starts, runs=1000 if quick else 4000, dt=0.01, edges="reflect",
                        lookup="nearest")
    if out:
        plot(controller, rows, out)
    return {"states": prob.grid.size, "hjb": hjb.status, "bk": bk.status, "checks": rows}


def plot(controller, rows, out) -> None:
    grid = controller.grid
    x, y = (a.points for a in grid.axes)
    U = controller.time_grid.reshape(grid.shape).T
    theta = controller.u_values.reshape(grid.shape).T
    fig, ax = plt.subplots(figsize=(5.5, 6))
    levels = ax.contourf(x, y, U, levels=20, cmap="viridis")
    fig.colorbar(levels, ax=ax, label="expected time U")
    s = (slice(None, None, max(1, len(y) // 16)), slice(None, None, max(1, len(x) // 10)))
    X, Y = np.meshgrid(x, y)
    ax.quiver(X[s], Y[s], np.cos(theta[s]), np.sin(theta[s]), color="white", scale=25, width=0.004)
    ax.add_patch(plt.Rectangle((WIDTH - 0.5, -0.5), 0.5, 1.0, color="tab:red", label="dock"))
    rng = np.random.default_rng(0)
    for _ in range(3):  # a few closed-loop paths from the first start
        path = _path(controller, np.array([0.5, 0.0]), rng)
        ax.plot(path[0], path[1], color="tab:orange", lw=1)
    ax.set_xlabel("x (across the river)")
    ax.set_ylabel("y (downstream)")
    row = rows[0]
    ax.set_title(f"Zermelo with diffusion: U = {row['U']:.2f}, simulated {row['mc_mean']:.2f}")
    ax.legend(loc="upper left")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def _path(controller, x, rng, dt=0.01):
    """One Euler-Maruyama path under the controller (for the picture only)."""
    points = [x.copy()]
    target = controller.problem.target
    for _ in range(20_000):
        theta = controller.control(x[:, None], lookup="linear")[0]
        current = 4 * C_MAX * x[0] * (WIDTH - x[0]) / WIDTH**2
        x = x + dt * np.array([np.cos(theta), current + np.sin(theta)]) \
            + SIGMA * np.sqrt(dt) * rng.standard_normal(2)
        x[0] = min(abs(x[0]), 2 * WIDTH - abs(x[0]))  # reflecting banks
        points.append(x.copy())
        if target.contains(controller.grid, x[:, None])[0]:
            break
    return np.array(points).T


if __name__ == "__main__":
    cli(run, __doc__.splitlines()[0], "zermelo_river.png")
