"""What the example scripts share: the command line (--quick, --out) and the closed-loop check."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import occtoolbox as occt

HERE = Path(__file__).parent


def check_states(controller, states, runs, dt, seed=1, edges="free", lookup="linear"):
    """Closed-loop Monte Carlo of ``controller`` from ``states`` (internal units, (ndim, n)), as rows
    of plain numbers: U, the Monte Carlo mean, its 95% CI, and whether they agree within
    max(2% of the mean, the CI half-width)."""
    result = occt.closed_loop(controller, np.asarray(states, float), runs=runs, dt=dt, seed=seed,
                              edges=edges, lookup=lookup)
    return [{"state": row.state, "U": row.U, "mc_mean": row.mc_mean, "ci95": list(row.ci95),
             "bias": row.bias, "reached": row.reached, "within": bool(row.within)}
            for row in result.states]


def cli(run, description: str, default_png: str) -> None:
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--quick", action="store_true", help="coarse grid and few runs (seconds)")
    parser.add_argument("--out", default=str(HERE / default_png), help="PNG to write")
    args = parser.parse_args()
    print(json.dumps(run(quick=args.quick, out=args.out), indent=2, default=float))
