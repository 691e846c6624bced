"""Two concurrent solves on the same cores against one alone, as a user meets them.

    python benchmarks/under_load.py [--problem FILE] [--repeats 2]

Runs ``occtoolbox solve FILE`` in fresh processes: alone, then two at once, ``--repeats`` times each,
with the solvers' thread adaptation on (the default) and off (``OCCTOOLBOX_ADAPT_THREADS=0``), and
prints the wall seconds and the ratio of the slower concurrent run to the solo median.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from occtoolbox.problems import path as shipped


def _command(problem: str, out: Path) -> list[str]:
    return [sys.executable, "-m", "occtoolbox", "solve", problem, "--out", str(out), "--force",
            "--json", "--quiet"]


def timed(problem: str, copies: int, folder: Path, adapt: bool) -> list[float]:
    env = {**os.environ, "OCCTOOLBOX_ADAPT_THREADS": "1" if adapt else "0"}
    start = time.perf_counter()
    procs = [subprocess.Popen(_command(problem, folder / f"c{i}.npz"), env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for i in range(copies)]
    walls = []
    for proc in procs:
        _, err = proc.communicate()
        if proc.returncode != 0:
            raise SystemExit(f"occtoolbox solve failed: {err.strip()}")
        walls.append(time.perf_counter() - start)
    return walls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problem", default=str(shipped("multi_vehicle_intercept.toml")))
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    print(f"machine      {os.cpu_count()} logical cores; problem {Path(args.problem).name}")
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        timed(args.problem, 1, folder, True)  # warm the numba cache
        for adapt in (True, False):
            solo = [timed(args.problem, 1, folder, adapt)[0] for _ in range(args.repeats)]
            pairs = [max(timed(args.problem, 2, folder, adapt)) for _ in range(args.repeats)]
            ratio = max(pairs) / statistics.median(solo)
            print(f"threads {'adapt' if adapt else 'fixed'}  solo {', '.join(f'{s:.2f}' for s in solo)}"
                  f" s; two at once {', '.join(f'{p:.2f}' for p in pairs)} s; slowest / solo "
                  f"{ratio:.2f}")


if __name__ == "__main__":
    main()
