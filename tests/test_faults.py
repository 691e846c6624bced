"""Faults survived (issue 25, item 5): a full disk while saving, SIGTERM mid-solve, and two
processes solving the same problem into one cache at once. Each ends in one line (or one valid
file), never in a partial file or a damaged old one. (A worker killed mid-task: test_study.py; a
cache that cannot be written: test_bad_inputs.py.)"""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from occtoolbox import SegmentController
from occtoolbox.cli import main
from occtoolbox.definition.problem_file import load_problem, problem_from_dict
from occtoolbox.errors import OutputPathError
from occtoolbox.solving.segment import solve_segment

LINE = {"name": "line", "axis": [{"name": "x", "lo": 0.0, "hi": 1.0, "n": 21}],
        "control": [{"name": "u", "lo": -1.0, "hi": 1.0, "n": 3}],
        "drift": {"x": "u"}, "diffusion": {"x": "0.1"}, "target": {"x": [0.9, 1.0]},
        "scheme": {"accuracy": "fast"}}
LINE_TOML = """name = "line"
[[axis]]
name = "x"
lo = 0.0
hi = 1.0
n = 21
[[control]]
name = "u"
lo = -1.0
hi = 1.0
n = 3
[drift]
x = "u"
[diffusion]
x = "0.1"
[target]
x = [0.9, 1.0]
[scheme]
accuracy = "fast"
"""


def _disk_full(monkeypatch):
    import occtoolbox.core._io as io_module

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(io_module.os, "fsync", full)


def test_a_full_disk_while_saving_leaves_the_old_file_and_no_partial_one(tmp_path, monkeypatch,
                                                                          capsys):
    controller = solve_segment(problem_from_dict(LINE))[0]
    path = controller.save(tmp_path / "c.npz")
    before = path.read_bytes()
    _disk_full(monkeypatch)
    with pytest.raises(OutputPathError, match=r"No space left on device.*unchanged"):
        controller.save(path, overwrite=True)
    (tmp_path / "line.toml").write_text(LINE_TOML)
    assert main(["solve", str(tmp_path / "line.toml"), "--out", str(path), "--force",
                 "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0], err
    assert main(["plot", str(path), "--out", str(tmp_path / "u.png")]) == 2
    assert "No space left on device" in capsys.readouterr().err
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.npz", "line.toml"]


def test_a_full_disk_while_writing_a_study_cell_keeps_the_cells_before_it(tmp_path, monkeypatch):
    pytest.importorskip("pyarrow")
    from occtoolbox.intercept import study

    rows = [{"cell": 0, "draw": 0, "mode": "switching", "mean_time": 1.0}]
    (tmp_path / "cells").mkdir()
    done = tmp_path / "cells" / "cell-00000-0000000.parquet"
    study._write_rows(done, rows, "digest", (0, 0, 1))
    before = done.read_bytes()

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(study.os, "fsync", full)
    with pytest.raises(OutputPathError, match=r"No space left on device.*--resume"):
        study._write_rows(tmp_path / "cells" / "cell-00001-0000000.parquet", rows, "digest",
                          (1, 0, 1))
    assert done.read_bytes() == before
    assert [p.name for p in (tmp_path / "cells").iterdir()] == [done.name]


def _default_sigint() -> None:
    """A job started in the background by a shell ignores SIGINT, and so would the solve it starts
    (Python keeps an inherited SIG_IGN); the default disposition survives exec, and Python then
    turns SIGINT into KeyboardInterrupt as it does in a terminal."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_mid_solve_exits_with_its_code_and_writes_nothing(tmp_path, signum, code):
    """The paper file's solve takes seconds; a signal during it ends the process with 128 + the
    signal's number, one line on stderr, and no controller or temporary file."""
    from occtoolbox.problems import path

    out = tmp_path / "paper.npz"
    env = {**os.environ, "OCCTOOLBOX_CACHE": str(tmp_path / "cache")}
    proc = subprocess.Popen([sys.executable, "-m", "occtoolbox", "solve",
                             str(path("multi_vehicle_intercept.toml")), "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                            cwd=tmp_path,  # not the checkout, whose occtoolbox/ is not the install
                            preexec_fn=_default_sigint)
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        time.sleep(0.1)
        line = proc.stderr.readline()  # the progress bar: the solve has begun
        if "[hjb" in line or "[chain" in line or "iter" in line:
            break
    time.sleep(1.0)
    assert proc.poll() is None, "the solve ended before the signal"
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == code, (proc.returncode, err[-500:])
    word = "terminated" if signum == signal.SIGTERM else "interrupted"
    assert f"occtoolbox solve: {word}" in err and "Traceback" not in err
    assert list(tmp_path.glob("*.npz")) == [] and list(tmp_path.glob(".*")) == []


_SOLVE_INTO_CACHE = """
import sys
from occtoolbox.solving.cache import cached_controller
from occtoolbox.definition.problem_file import load_problem
controller, hit, path = cached_controller(load_problem(sys.argv[1]))
print(hit, path)
"""


def test_two_processes_solving_into_one_cache_leave_one_valid_entry(tmp_path):
    problem_file = tmp_path / "line.toml"
    problem_file.write_text(LINE_TOML.replace("n = 21", "n = 2001"))
    env = {**os.environ, "OCCTOOLBOX_CACHE": str(tmp_path / "cache")}
    procs = [subprocess.Popen([sys.executable, "-c", _SOLVE_INTO_CACHE, str(problem_file)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                              cwd=tmp_path)
             for _ in range(2)]
    outs = [p.communicate(timeout=300) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    entries = [p for p in (tmp_path / "cache").rglob("*") if p.is_file()]
    assert len(entries) == 1 and entries[0].suffix == ".npz", entries
    problem = load_problem(problem_file)
    again = SegmentController.load(entries[0], problem=problem)
    assert np.isfinite(again.time_grid).all() and again.time_grid.max() > 0
