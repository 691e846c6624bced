"""``occtoolbox warmup`` (issue 26, item 1): after it, the paper file's solve and check compile
nothing; numba only loads what the warm-up compiled."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from occtoolbox.problems import path

_COUNT_COMPILES = """
import json, sys
from numba.core import event
compiled = []
class Listener(event.Listener):
    def on_start(self, ev):
        pass
    def on_end(self, ev):
        compiled.append(getattr(ev.data.get("dispatcher"), "__name__", "?"))
event.register("numba:compile", Listener())
from occtoolbox.cli import main
assert main(["solve", sys.argv[1], "--out", "c.npz", "--quiet"]) == 0
assert main(["check", "c.npz", "--sample", "2", "--runs", "20", "--quiet"]) == 0
print(json.dumps(compiled))
"""


@pytest.mark.slow
def test_after_warmup_the_paper_solve_and_check_compile_nothing(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba"),
           "OCCTOOLBOX_CACHE": str(tmp_path / "cache")}

    def run(*argv):
        done = subprocess.run([sys.executable, *argv], env=env, cwd=tmp_path, capture_output=True,
                              text=True, timeout=1200)
        assert done.returncode == 0, done.stderr[-2000:]
        return done.stdout.strip().splitlines()[-1]

    report = json.loads(run("-m", "occtoolbox", "warmup", "--json", "--quiet"))
    assert report["compile_events"] > 50 and set(report["stages"]) >= {
        "closed loop, nearest and linear lookups", "intercept simulator and supervisor"}
    assert json.loads(run("-c", _COUNT_COMPILES, str(path("multi_vehicle_intercept.toml")))) == []
    again = json.loads(run("-m", "occtoolbox", "warmup", "--json", "--quiet"))
    assert again["compile_events"] == 0 and again["seconds"] < report["seconds"]
