"""Studies on Dask as users run them: 2 workers against 1 on a 40-cell study, the per-cell overhead,
and the 1000-draw paper-conditioned ensemble at 1000 runs per draw and mode.

    python benchmarks/study_scaling.py [--cells-only] [--repeats K] [--json]

Prints seconds, speed-up and overhead; the reference for the overhead is the same 40 cells run in
this process without Dask. The overhead is that of the tasks; starting the cluster, solving the
segment and warming each worker up (loading the compiled kernels) are fixed costs, reported apart.
The segment controller comes from the user cache (solved on the first run).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from occtoolbox.intercept.study import cell_problem, load_study, run_cell, run_study
from occtoolbox.problems import path as shipped
from occtoolbox.solving.cache import cached_controller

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


def _half(args) -> float:
    """Seconds for cells ``[lo, hi)`` of the 40-cell study in a plain process of its own."""
    folder, lo, hi = args
    import numba

    numba.set_num_threads(1)
    spec = forty_cells(Path(folder))
    controller = cached_controller(cell_problem(spec, {}))[0]
    run_cell(spec, lo, spec.cells()[lo], controller)  # load the kernels first, as a worker does
    start = time.perf_counter()
    for i in range(lo, hi):
        run_cell(spec, i, spec.cells()[i], controller)
    return time.perf_counter() - start


def hardware_ceiling(folder: Path, cells: int) -> float:
    """The speed-up two plain processes get on this machine, no Dask: the 40 cells in one process,
    against two processes with 20 each at the same time (the slower one counts)."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1) as pool:
        one = pool.submit(_half, (str(folder), 0, cells)).result()
    with ProcessPoolExecutor(2) as pool:
        two = max(pool.map(_half, [(str(folder), 0, cells // 2), (str(folder), cells // 2, cells)]))
    return one / two


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cells-only", action="store_true", help="skip the 1000-draw ensemble")
    parser.add_argument("--repeats", type=int, default=2, help="interleaved repeats (best kept)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {args.repeats}")
    report = {"machine": machine()}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        spec = forty_cells(tmp)
        controller = cached_controller(cell_problem(spec, {}))[0]
        run_cell(spec, 0, spec.cells()[0], controller)  # this process's own warm-up
        # this machine's speed drifts by up to 2x over tens of seconds (shared host), so the three
        # measurements are interleaved and repeated, and the best of each is kept (as timeit does)
        in_process, runs, ceilings = [], {1: [], 2: []}, []
        for repeat in range(args.repeats):
            start = time.perf_counter()
            for i, cell in enumerate(spec.cells()):  # the same 40 cells, without Dask
                run_cell(spec, i, cell, controller)
            in_process.append((time.perf_counter() - start) / len(spec.cells()))
            for workers in (1, 2):
                t0 = time.perf_counter()
                result = run_study(spec, out=tmp / f"w{workers}-{repeat}", workers=workers)
                runs[workers].append({"wall": round(time.perf_counter() - t0, 2),
                                      **result.summary["stages"]})
            ceilings.append(hardware_ceiling(tmp, len(spec.cells())))
        per_cell = min(in_process)
        best = {w: min(r, key=lambda x: x["tasks"]) for w, r in runs.items()}
        tasks = {w: r["tasks"] for w, r in best.items()}
        report["forty_cells"] = {
            "cells": len(spec.cells()), "runs_per_mode": spec.runs, "repeats": args.repeats,
            "in_process_seconds_per_cell": round(per_cell, 3),
            "in_process_all": [round(x, 3) for x in in_process],
            "workers": best, "all_runs": runs,
            "speedup_2_vs_1_tasks": round(tasks[1] / tasks[2], 2),
            "speedup_2_vs_1_wall": round(best[1]["wall"] / best[2]["wall"], 2),
            "speedup_two_plain_processes": [round(c, 2) for c in ceilings],
            "overhead_per_cell_1_worker": round(tasks[1] / len(spec.cells()) / per_cell - 1, 3),
            # the same two in one run, immune to the machine's drift: the tasks' wall against the
            # seconds spent inside them
            "overhead_in_run_1_worker": [round(r["tasks"] / r["compute"] - 1, 3) for r in runs[1]],
            "efficiency_2_workers": [round(r["compute"] / (2 * r["tasks"]), 3) for r in runs[2]],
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
    print(f"40 cells     in-process {f['in_process_seconds_per_cell']} s per cell (best of "
          f"{f['in_process_all']})")
    for w, r in f["workers"].items():
        print(f"  {w} worker{'s' if w > 1 else ' '}  wall {r['wall']} s (cluster {r['cluster']}, "
              f"segments {r['segments']}, warm-up {r['warm_up']}, tasks {r['tasks']})")
    print(f"  speed-up 2 vs 1: {f['speedup_2_vs_1_tasks']}x on the tasks, "
          f"{f['speedup_2_vs_1_wall']}x wall; overhead per cell {100 * f['overhead_per_cell_1_worker']:.1f}%")
    print(f"  in the same run: 1 worker's tasks take {f['overhead_in_run_1_worker']} more than "
          f"their own compute; 2 workers keep both cores {f['efficiency_2_workers']} busy")
    print(f"  the machine's own ceiling, two plain processes without Dask: "
          f"{f['speedup_two_plain_processes']}x")
    if "ensemble_1000" in report:
        e = report["ensemble_1000"]
        print(f"ensemble     1000 draws x 1000 runs x 2 modes on 2 workers: {e['wall']} s; median "
              f"ratio {e['median_ratio']:.3f}, IQR [{e['iqr'][0]:.3f}, {e['iqr'][1]:.3f}]")


if __name__ == "__main__":
    main()
