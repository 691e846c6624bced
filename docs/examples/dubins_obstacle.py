"""A Dubins car reaches a goal around an obstacle, with noise on its heading.

The car moves at speed 1 and turns at rate ``w`` in {-1, 0, 1} (minimum turn radius 1); white noise
``sigma`` perturbs the heading. It starts at the origin, heading straight at a box it must not
enter, and has to reach a goal box behind it. The avoid set costs M = 1000 in the HJB, so the
policy goes around; U is the expected time under that policy. Two references: the closed-loop
Monte Carlo of the controller (for U), and CasADi's deterministic minimum time T* around the same
box (sigma = 0), which the noisy expected time should exceed by a little. The minimum-time solve
takes 20-30 s (IPOPT from six guesses around a symmetric obstacle), so only the full mode runs it;
the controller's own policy is one of its guesses.

    python docs/examples/dubins_obstacle.py [--quick] [--out dubins_obstacle.png]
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

OBSTACLE = {"x": [3.0, 5.0], "y": [-1.5, 1.5]}
GOAL = {"x": [8.0, 9.0], "y": [-0.5, 0.5]}


def problem(quick: bool, sigma: float = 0.1) -> occt.SegmentProblem:
    step = 0.2 if quick else 0.1
    return occt.problem_from_dict({
        "name": "dubins_obstacle",
        "parameters": {"sigma": sigma},
        "axis": [{"name": "x", "lo": -2.0, "hi": 11.0, "step": step},
                 {"name": "y", "lo": -5.0, "hi": 5.0, "step": step},
                 {"name": "theta", "lo": -180, "hi": 180, "step": 10 if quick else 5,
                  "periodic": True, "units": "deg"}],
        "control": [{"name": "w", "lo": -1.0, "hi": 1.0, "n": 3}],
        "drift": {"x": "cos(theta)", "y": "sin(theta)", "theta": "w"},
        "diffusion": {"theta": "sigma"},
        "target": GOAL,
        "avoid": [OBSTACLE],
        "costs": {"running": 1, "penalty": 1000},
        "scheme": {"name": "semi-lagrangian", "courant": 1.5},
    })


def run(quick: bool = False, out=None) -> dict:
    prob = problem(quick)
    controller, hjb, bk = occt.solve_segment(prob)
    start = np.array([[0.0], [0.0], [0.0]])
    rows = check_states(controller, start, runs=1000 if quick else 4000, dt=0.02, lookup="nearest")
    result = {"states": prob.grid.size, "hjb": hjb.status, "bk": bk.status, "checks": rows,
              "T_star": None}
    if not quick and "casadi-mintime" in occt.available_solvers("mintime"):
        deterministic = problem(quick, sigma=0.0)
        solver = occt.get_solver("casadi-mintime", problem=deterministic)

        def policy(x, t=0.0):
            return np.atleast_1d(controller.control(np.asarray(x, float).reshape(3, 1))[0])

        best = solver.solve(deterministic, start[:, 0], options=occt.MinTimeOptions(intervals=40),
                            guess_policies=[policy])
        result["T_star"] = float(best.value)
        result["T_star_status"] = best.status
    if out:
        plot(controller, rows, result.get("T_star"), out)
    return result


def plot(controller, rows, t_star, out) -> None:
    grid = controller.grid
    x, y, th = (a.points for a in grid.axes)
    U = controller.time_grid.reshape(grid.shape)
    k = int(np.argmin(np.abs(th)))  # heading 0 slice
    fig, ax = plt.subplots(figsize=(7, 5))
    shown = np.where(U[:, :, k] > 0, U[:, :, k], np.nan).T
    levels = ax.contourf(x, y, np.minimum(shown, 40), levels=20, cmap="viridis")
    fig.colorbar(levels, ax=ax, label="U at heading 0 (clipped at 40)")
    for box, colour, label in ((OBSTACLE, "black", "obstacle"), (GOAL, "tab:red", "goal")):
        (x0, x1), (y0, y1) = box["x"], box["y"]
        ax.add_patch(plt.Rectangle((x0, y0), x1 - x0, y1 - y0, color=colour, alpha=0.8,
                                   label=label))
    rng = np.random.default_rng(0)
    for _ in range(4):
        path = _path(controller, np.zeros(3), rng)
        ax.plot(path[0], path[1], color="tab:orange", lw=1)
    row = rows[0]
    title = f"Dubins car: U = {row['U']:.2f}, simulated {row['mc_mean']:.2f}"
    if t_star is not None:
        title += f", T* (sigma = 0) = {t_star:.2f}"
    ax.set_title(title)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.legend(loc="lower left")
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def _path(controller, x, rng, dt=0.02):
    sigma = controller.problem.sde.params["sigma"]
    points = [x.copy()]
    for _ in range(5000):
        w = controller.control(x[:, None])[0]
        x = x + dt * np.array([np.cos(x[2]), np.sin(x[2]), w])
        x[2] += sigma * np.sqrt(dt) * rng.standard_normal()
        points.append(x.copy())
        if controller.problem.target.contains(controller.grid, x[:, None])[0]:
            break
    return np.array(points).T


if __name__ == "__main__":
    cli(run, __doc__.splitlines()[0], "dubins_obstacle.png")
