"""Wall time of ``occtoolbox reproduce``: cold (empty controller cache and numba cache, as on a fresh
install) and warm (controller cached).

    python benchmarks/reproduce_time.py [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from _machine import machine


def timed(env: dict, out: Path) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "occtoolbox", "reproduce", "--out", str(out), "--force",
                    "--quiet", "--json"], env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ, OCCTOOLBOX_CACHE=f"{tmp}/cache", NUMBA_CACHE_DIR=f"{tmp}/numba")
        cold = timed(env, Path(tmp) / "out")
        warm = timed(env, Path(tmp) / "out")
    result = {"machine": machine(), "cold_seconds": round(cold, 1), "warm_seconds": round(warm, 1),
              "bar_cold_seconds": 180, "bar_warm_seconds": 30}
    if args.json:
        print(json.dumps(result))
    else:
        m = result["machine"]
        print(f"machine  {m['cores']} cores, {m['cpu']}")
        print(f"cold     {cold:6.1f} s  (solve + numba compile + 2 x 1000 runs; bar 180 s)")
        print(f"warm     {warm:6.1f} s  (controller from cache; bar 30 s)")


if __name__ == "__main__":
    main()
