"""The paper's intercept from the library API alone: one segment controller, three vehicles, and the
switching supervisor of Theorem 1, against chasing the first vehicle to the end.

The pursuer flies at speed 1 and turns at rate {-0.05, 0, 0.05}; each ground vehicle drives at 0.5
and steers at random. One segment controller (the paper's problem on a coarser grid) serves every
vehicle. The supervisor switches to another vehicle when its expected time is at least a fraction
p shorter (rule (8)), and stops switching once the active expected time is below a threshold.
References are the theorem's own guarantees, checked on every run: (a) after s switches the active
expected time is at most (1 - p)^s times the initial one, and (b) no run switches more than
``switch_bound(U(0), threshold, p)`` times.

    python docs/examples/intercept_switching.py [--quick] [--out intercept_switching.png]
"""

from __future__ import annotations

import math
from dataclasses import replace

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

import occtoolbox as occt
from occtoolbox.definition.problem_file import read_toml
from occtoolbox.problems import path as shipped

if __package__ in (None, ""):
    from _common import cli
else:
    from ._common import cli

P, THRESHOLD = 0.05, 20.0


def segment_problem(quick: bool) -> occt.SegmentProblem:
    """The shipped paper segment, on a coarser grid in quick mode."""
    data = read_toml(shipped("multi_vehicle_intercept.toml"))
    if quick:
        data["axis"][0]["n"] = 40
        for axis in data["axis"][1:]:
            axis["step"] = 10
    return occt.problem_from_dict(data, "intercept segment")


def scenario() -> occt.Scenario:
    """Three vehicles around a pursuer at the origin heading east, all inside the grid (r <= 204),
    so that every U the supervisor compares is an expected time and not a clipped one."""
    deg = math.radians
    vehicles = (occt.Pose(0.0, 80.0, deg(90)), occt.Pose(160.0, -40.0, deg(150)),
                occt.Pose(-120.0, 0.0, 0.0))
    return occt.Scenario(shipped("multi_vehicle_intercept.toml"), occt.Pose(0.0, 0.0, 0.0), vehicles,
                         p=P, threshold=THRESHOLD)


def run(quick: bool = False, out=None) -> dict:
    controller, hjb, bk = occt.solve_segment(segment_problem(quick))
    scen = scenario()
    options = occt.SimulationOptions(dt=1.0, runs=300 if quick else 2000, seed=7, record_run=0)
    results = {}
    for mode, switching in (("switching", True), ("no_switching", False)):
        results[mode] = occt.simulate(controller, replace(scen, switching=switching), options)
    sw = results["switching"]
    initial = np.asarray(sw.log.U_initial)
    bounds = np.array([occt.switch_bound(U0, THRESHOLD, P) for U0 in initial])
    summary = {mode: r.summary() for mode, r in results.items()}
    summary.update({
        "theorem_a_holds": bool(sw.log.theorem_a_holds(options.runs).all()),
        "theorem_b_holds": bool((sw.switches <= bounds).all()),
        "max_switches": int(sw.switches.max()),
        "switch_bound": int(bounds.max()),
        "hjb": hjb.status, "bk": bk.status,
    })
    if out:
        # show a run that switched: the same seed gives the same runs, so re-record that one
        switched = np.flatnonzero(sw.switches > 0)
        if switched.size:
            shown = occt.simulate(controller, scen, replace(options, record_run=int(switched[0])))
            results = {**results, "switching": shown}
        plot(results, out)
    return summary


def plot(results, out) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    record = results["switching"].record
    pursuer = np.asarray(record["pursuer"])
    vehicles = np.asarray(record["vehicles"])
    active = np.asarray(record["active"])
    colours = ["tab:red", "tab:green", "tab:blue"]
    for j in range(vehicles.shape[1]):
        axes[0].plot(vehicles[:, j, 0], vehicles[:, j, 1], color=colours[j], lw=1,
                     label=f"vehicle {j + 1}")
    for j in range(vehicles.shape[1]):  # the pursuer, coloured by the vehicle it pursues
        on = active == j
        axes[0].scatter(pursuer[on, 0], pursuer[on, 1], s=2, color=colours[j])
    axes[0].plot(*pursuer[0, :2], "k^", label="pursuer start")
    axes[0].set_aspect("equal")
    count = len(record["switches"])
    axes[0].set_title(f"a run with {count} switch{'es' if count != 1 else ''} (pursuer coloured "
                      "by its target)", fontsize=10)
    axes[0].legend(fontsize=8)
    for mode, colour in (("switching", "tab:blue"), ("no_switching", "tab:grey")):
        t = np.sort(results[mode].capture_time[results[mode].captured])
        mean, (lo, hi) = results[mode].mean_time()
        axes[1].step(t, np.arange(1, t.size + 1) / t.size, where="post", color=colour,
                     label=f"{mode.replace('_', ' ')}: mean {mean:.0f} [{lo:.0f}, {hi:.0f}]")
    axes[1].set_xlabel("capture time")
    axes[1].set_ylabel("fraction of runs captured")
    axes[1].legend(fontsize=8)
    axes[1].grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


if __name__ == "__main__":
    cli(run, __doc__.splitlines()[0], "intercept_switching.png")
