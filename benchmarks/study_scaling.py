"""Studies on Dask as users run them: 2 workers against 1 on a 40-cell study, the per-cell overhead,
and the 1000-draw paper-conditioned ensemble at 1000 runs per draw and mode.

    python benchmarks/study_scaling.py [--cells-only] [--json]

Prints seconds, speed-up and overhead; the reference for the overhead is the same cell run in this
process without Dask. The segment controller comes from the user cache (solved on the first run).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from occtoolbox.cache import cached_controller
from occtoolbox.intercept.study import cell_problem, load_study, run_cell, run_study
from occtoolbox.problems import path as shipped

from _machine import machine, peak_rss_mb

FORTY = """
name = "forty_cells"
base = "{base}"
draws = 1
runs = 1000
seed = 3

[axes]
p = [0.01, 0.02, 0.03, 0.05, 0.07, 0.1, 0.15, 0.2, 0.3, 0.4]
threshold = [0.0, 25.0, 50.0, 100.0]
"""


def forty_cells(folder: Path):
    study = folder / "forty.toml"
    study.write_text(FORTY.format(base=shipped("five_vehicle_scenario.toml")))
    return load_study(study)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells-only", action="store_true", help="skip the 1000-draw ensemble")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    report = {"machine": machine()}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        spec = forty_cells(tmp)
        controller = cached_controller(cell_problem(spec, {}))[0]
        start = time.perf_counter()
        reference = [run_cell(spec, i, cell, controller) for i, cell in enumerate(spec.cells()[:4])]
        per_cell = (time.perf_counter() - start) / len(reference)
        runs = {}
        for workers in (1, 2):
            t0 = time.perf_counter()
            result = run_study(spec, out=tmp / f"w{workers}", workers=workers)
            runs[workers] = {"wall": round(time.perf_counter() - t0, 2), **result.summary["stages"]}
        tasks = {w: r["tasks"] for w, r in runs.items()}
        report["forty_cells"] = {
            "cells": len(spec.cells()), "runs_per_mode": spec.runs,
            "in_process_seconds_per_cell": round(per_cell, 3),
            "workers": runs,
            "speedup_2_vs_1_tasks": round(tasks[1] / tasks[2], 2),
            "speedup_2_vs_1_wall": round(runs[1]["wall"] / runs[2]["wall"], 2),
            "overhead_per_cell_1_worker": round(tasks[1] / len(spec.cells()) / per_cell - 1, 3),
        }
        if not args.cells_only:
            ensemble = load_study(shipped("studies/paper_ensemble.toml")).with_sizes(draws=1000,
                                                                                     runs=1000)
            t0 = time.perf_counter()
            result = run_study(ensemble, out=tmp / "ensemble", workers=2)
            report["ensemble_1000"] = {"draws": 1000, "runs_per_mode": 1000, "workers": 2,
                                       "wall": round(time.perf_counter() - t0, 1),
                                       **result.summary["stages"],
                                       "median_ratio": result.summary["ratio"]["median"],
                                       "iqr": [result.summary["ratio"]["q25"],
                                               result.summary["ratio"]["q75"]]}
    report["peak_rss_mb_driver"] = peak_rss_mb()
    if args.json:
        print(json.dumps(report))
        return
    print(f"machine      {report['machine']}")
    f = report["forty_cells"]
    print(f"40 cells     in-process {f['in_process_seconds_per_cell']} s per cell")
    for w, r in f["workers"].items():
        print(f"  {w} worker{'s' if w > 1 else ' '}  wall {r['wall']} s (cluster {r['cluster']}, "
              f"segments {r['segments']}, tasks {r['tasks']})")
    print(f"  speed-up 2 vs 1: {f['speedup_2_vs_1_tasks']}x on the tasks, "
          f"{f['speedup_2_vs_1_wall']}x wall; overhead per cell {100 * f['overhead_per_cell_1_worker']:.1f}%")
    if "ensemble_1000" in report:
        e = report["ensemble_1000"]
        print(f"ensemble     1000 draws x 1000 runs x 2 modes on 2 workers: {e['wall']} s; median "
              f"ratio {e['median_ratio']:.3f}, IQR [{e['iqr'][0]:.3f}, {e['iqr'][1]:.3f}]")


if __name__ == "__main__":
    main()
