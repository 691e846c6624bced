"""Per-step cost of the intercept simulator: a mixed fleet of 5 vehicles with 5 different
controllers against the paper's case, 5 vehicles sharing one controller (issue 14: at most 2x).

Both run the same number of steps (no switching, and a horizon too short for any capture), so
the ratio is the cost of reading 5 tables instead of one. The fresh-process wall time of
``occtoolbox simulate problems/mixed_fleet_scenario.toml`` (controllers cached) is timed too.

    python benchmarks/mixed_fleet.py [--runs 1000] [--steps 300] [--repeat 5] [--lookup L] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from occtoolbox import SimulationOptions, load_scenario, simulate
from occtoolbox.intercept import load_fleet
from occtoolbox.problems import path as shipped

from _machine import machine, peak_rss_mb


def per_step(controllers, scenario, options, repeat: int) -> float:
    """Best of ``repeat`` runs, in seconds per simulated step (all runs alive throughout)."""
    simulate(controllers, scenario, replace(options, runs=8))  # compile and warm up
    best = float("inf")
    for _ in range(repeat):
        start = time.perf_counter()
        result = simulate(controllers, scenario, options)
        best = min(best, time.perf_counter() - start)
    if result.captured.any():
        raise SystemExit("a run was captured; use fewer --steps so that both cases do equal work")
    return best / (options.steps + 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=1000)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--lookup", choices=("nearest", "linear"),
                        help="how the tables are read (default: the scenario's)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    mixed = replace(load_scenario(shipped("mixed_fleet_scenario.toml")), switching=False)
    start = time.perf_counter()
    kinds, solved = load_fleet(mixed)
    t_controllers = time.perf_counter() - start
    # five different tables: the fleet's three kinds, and copies for the vehicles sharing one
    distinct = [replace(c) if i in (1, 4) else c for i, c in enumerate(kinds)]
    assert len({id(c) for c in distinct}) == 5
    shared = kinds[2]                          # the paper problem's controller, for all five
    options = SimulationOptions(runs=args.runs, seed=1, dt=1.0, max_time=float(args.steps),
                                lookup=args.lookup or mixed.simulation.lookup)
    t_shared = per_step(shared, mixed, options, args.repeat)
    t_mixed = per_step(distinct, mixed, options, args.repeat)

    env = dict(os.environ)
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "occtoolbox", "simulate",
                    str(shipped("mixed_fleet_scenario.toml")), "--json", "--quiet"],
                   env=env, check=True, stdout=subprocess.DEVNULL)
    t_cli = time.perf_counter() - start
    result = {
        "machine": machine(),
        "runs": args.runs, "steps": options.steps + 1, "vehicles": len(mixed.vehicles),
        "lookup": options.lookup,
        "shared_ms_per_step": round(1e3 * t_shared, 4),
        "mixed_ms_per_step": round(1e3 * t_mixed, 4),
        "ratio": round(t_mixed / t_shared, 3), "bar_ratio": 2.0,
        "controllers_seconds": round(t_controllers, 2),
        "controllers_from_cache": [e["hit"] for e in solved],
        "cli_simulate_seconds": round(t_cli, 2),
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }
    if args.json:
        print(json.dumps(result))
        return
    print(f"machine      {result['machine']}")
    print(f"per step     shared controller {result['shared_ms_per_step']:.3f} ms, five controllers "
          f"{result['mixed_ms_per_step']:.3f} ms: ratio {result['ratio']:.2f} (bar 2)")
    print(f"             ({args.runs} runs x {len(mixed.vehicles)} vehicles, {options.steps + 1} "
          f"steps, best of {args.repeat})")
    print(f"controllers  {t_controllers:.1f} s (from cache: {result['controllers_from_cache']})")
    print(f"CLI          occtoolbox simulate mixed_fleet_scenario.toml: {t_cli:.1f} s wall, fresh "
          "process")
    print(f"peak RSS     {result['peak_rss_mb']:.0f} MB")


if __name__ == "__main__":
    main()
