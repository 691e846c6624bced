"""Memory and time per state above 3-D: a d-dimensional Brownian exit (drift and noise on x0, pure
noise on the other axes, target x0 = L) built and solved (HJB + Kolmogorov) in a fresh process per
grid, so that each peak RSS is that grid's alone.

    python benchmarks/dimensions.py [--grids 3x64 3x102 4x24 4x32 5x12 5x16 5x20 6x8 6x10]
                                    [--controls 3] [--precision double|single] [--json]

Each grid is ``DxN`` (D axes of N nodes). Prints states, seconds, peak RSS, the chain's own bytes,
and the error of U against the 1-D closed form (it holds on every grid; see
tests/test_high_dimensions.py). Marginal bytes per state come from consecutive grids of the same D.
``--precision single`` stores the jump probabilities as float32 (``[scheme] precision``).
"""

from __future__ import annotations

import argparse
import itertools
import json
import subprocess
import sys

CHILD = """
import json, resource, sys, time
import numpy as np
from occtoolbox import problem_from_dict, solve_segment
d, n, k = (int(v) for v in sys.argv[1:4])
precision = sys.argv[4]
data = {"name": f"brownian_{d}d", "parameters": {"mu": 0.5, "sigma": 1.0},
        "axis": [{"name": f"x{i}", "lo": 0.0, "hi": 2.0, "n": n} for i in range(d)],
        "control": [{"name": "u", "lo": -0.5, "hi": 0.5, "n": k}],
        "drift": {"x0": "mu + u", **{f"x{i}": "0*u" for i in range(1, d)}},
        "diffusion": {f"x{i}": "sigma" for i in range(d)},
        "target": {"x0": [2.0, 2.0]}, "costs": {"running": 1, "penalty": 0},
        "solver": {"hjb": "mca-pi", "tol": 1e-6, "bk_tol": 1e-6},
        "scheme": {"precision": precision}}
problem = problem_from_dict(data)
t0 = time.perf_counter()
controller, hjb, bk = solve_segment(problem)
seconds = time.perf_counter() - t0
x = problem.coordinates[:, ::max(1, problem.grid.size // 500)]
m = 1.0
exact = (2.0 - x[0]) / m - (np.exp(-2 * m * x[0]) - np.exp(-2 * m * 2.0)) / (2 * m * m)
print(json.dumps({"states": problem.grid.size, "seconds": round(seconds, 2),
                  "hjb_ok": bool(hjb.success), "bk_ok": bool(bk.success),
                  # probabilities, holding times (cost_dt is dt itself: minimum time), neighbours
                  # and status
                  "chain_bytes_per_state": k * (2 * d * (4 if precision == "single" else 8) + 8)
                                           + 16 * d + 1,
                  "error_vs_closed_form": float(np.abs(controller.expected_time(x) - exact).max()),
                  "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)}))
"""

DEFAULT = ("3x64", "3x102", "4x24", "4x32", "5x12", "5x16", "5x20", "6x8", "6x10")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--grids", nargs="+", default=list(DEFAULT))
    parser.add_argument("--controls", type=int, default=3)
    parser.add_argument("--precision", choices=("double", "single"), default="double")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    rows = []
    for grid in args.grids:
        try:
            d, n = (int(v) for v in grid.lower().split("x"))
        except ValueError:
            parser.error(f"--grids: {grid!r} is not DxN, such as 4x24 (4 axes of 24 nodes)")
        out = subprocess.run([sys.executable, "-c", CHILD, str(d), str(n), str(args.controls),
                              args.precision], capture_output=True, text=True, check=True)
        rows.append({"ndim": d, "n": n, "controls": args.controls, "precision": args.precision,
                     **json.loads(out.stdout.strip().splitlines()[-1])})
    for prev, row in itertools.pairwise(rows):
        if prev["ndim"] == row["ndim"]:
            row["marginal_bytes_per_state"] = round((row["peak_rss_mb"] - prev["peak_rss_mb"]) * 2**20
                                                    / (row["states"] - prev["states"]))
    if args.json:
        print(json.dumps(rows))
        return
    for r in rows:
        marginal = r.get("marginal_bytes_per_state")
        extra = f", marginal {marginal} B/state" if marginal else ""
        print(f"{r['ndim']}-D {r['n']}^{r['ndim']} = {r['states']:>9,} states x {r['controls']} controls: "
              f"{r['seconds']:6.2f} s, peak {r['peak_rss_mb']:5d} MB (chain {r['chain_bytes_per_state']} "
              f"B/state{extra}), max |U - closed form| {r['error_vs_closed_form']:.4f}")


if __name__ == "__main__":
    main()
