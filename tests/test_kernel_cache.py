"""numba keeps occtoolbox's kernels in the user's cache folder, not beside the installed sources,
so that uninstalling leaves nothing in site-packages (occtoolbox/core/kernel_cache.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

import occtoolbox
from occtoolbox.core import kernel_cache
from occtoolbox.solvers import kernels as solver_kernels

# one small cached kernel of the solvers' folder and one of the package's own
_RUN = """
import json
import numpy as np
from occtoolbox.core import table_kernels
from occtoolbox.solvers import kernels
out = np.empty(4)
kernels.scale_into(np.arange(4.0), 2.0, out)
index = table_kernels.nearest_index(np.array([[0.4]]), 0, np.array([0.0]), np.array([1.0]),
                                    np.array([3]), np.array([False]))
stats = [kernels.scale_into.stats, table_kernels.nearest_index.stats]
print(json.dumps({"out": out.tolist(), "index": int(index),
                  "hits": sum(sum(s.cache_hits.values()) for s in stats),
                  "misses": sum(sum(s.cache_misses.values()) for s in stats)}))
"""


def _run(tmp_path: Path, **extra: str) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env.update(XDG_CACHE_HOME=str(tmp_path / "xdg"), **extra)
    done = subprocess.run([sys.executable, "-c", _RUN], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def _index_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*.nbi"))


@pytest.mark.skipif(sys.platform != "linux", reason="platformdirs reads XDG_CACHE_HOME on Linux")
def test_kernels_are_cached_in_the_users_folder_and_loaded_from_it(tmp_path):
    start = time.time()
    first = _run(tmp_path)
    second = _run(tmp_path)
    assert first["out"] == second["out"] == [0.0, 2.0, 4.0, 6.0] and first["index"] == 0
    assert (first["misses"], first["hits"]) == (2, 0)
    assert (second["misses"], second["hits"]) == (0, 2)
    names = _index_files(tmp_path / "xdg" / "occtoolbox" / "numba")
    assert any(n.startswith("kernels.scale_into-") for n in names)
    assert any(n.startswith("table_kernels.nearest_index-") for n in names)
    # and nothing new beside the sources (an older install's files may be there)
    beside = Path(solver_kernels.__file__).parent / "__pycache__"
    assert all(f.stat().st_mtime < start for f in beside.glob("kernels.scale_into-*"))


@pytest.mark.skipif(sys.platform != "linux", reason="platformdirs reads XDG_CACHE_HOME on Linux")
def test_numba_cache_dir_still_decides_where_it_is_set(tmp_path):
    _run(tmp_path, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    assert any(n.startswith("kernels.scale_into-") for n in _index_files(tmp_path / "numba"))
    assert not _index_files(tmp_path / "xdg")


def test_the_locator_serves_only_occtoolbox_files():
    roots = kernel_cache.PackageCacheLocator.roots
    assert Path(occtoolbox.__file__).resolve().parent in roots
    assert kernel_cache._inside(solver_kernels.__file__, roots)
    assert not kernel_cache._inside(pytest.__file__, roots)
