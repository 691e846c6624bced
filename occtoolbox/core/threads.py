"""Numba threads that give way when other processes want the cores.

The parallel kernels synchronise at barriers, so a kernel waits for its slowest thread. When another
process runs on the same cores, one of our threads is often descheduled and the rest wait: two
concurrent paper-grid solves on 2 cores took 17-27 s each against 4.5-5.2 s alone. The solvers
therefore check, between kernel calls, how many other threads the machine is running (Linux
``/proc/loadavg``) and use only the cores left free, at least one. The kernels give the same result
for any thread count (tests/test_parallel.py), so this changes timings only.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator

import numba

#: Set to "0" to keep numba's thread count fixed (for benchmarks of the parallel kernels).
ENV = "OCCTOOLBOX_ADAPT_THREADS"
#: Readings per check (about 0.1 ms each).
SAMPLES = 5


def _own_running() -> int:
    """Runnable threads of this process: the caller and any worker still spinning after a kernel."""
    count = 0
    for task in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{task}/stat") as fh:
                # the state follows the parenthesised command name, which may contain spaces
                if fh.read().rsplit(")", 1)[1].split()[0] == "R":
                    count += 1
        except (OSError, IndexError):
            continue
    return max(count, 1)


def others_running() -> int | None:
    """Runnable threads on the machine outside this process, or None where unknown (not Linux)."""
    try:
        with open("/proc/loadavg") as fh:
            running = int(fh.read().split()[3].split("/")[0])
        own = _own_running()
    except (OSError, ValueError, IndexError):
        return None
    return max(running - own, 0)


@contextlib.contextmanager
def adaptive_threads() -> Iterator[Callable[[], int]]:
    """Within the block, the yielded function sets numba's thread count to the free cores (at most
    the count on entry, at least 1) and returns it; on exit the count on entry is restored."""
    ceiling = numba.get_num_threads()
    enabled = os.environ.get(ENV, "1") != "0"

    def adapt() -> int:
        readings = [others_running() for _ in range(SAMPLES)] if enabled else [None]
        if None in readings:
            return numba.get_num_threads()
        # the median of a few quick readings: a lone one is often a transient (a daemon waking, a
        # worker of ours not yet asleep), and a cycle on fewer threads than needed costs time
        busy = sorted(readings)[SAMPLES // 2]
        threads = max(1, min(ceiling, ceiling - busy))
        if threads != numba.get_num_threads():
            numba.set_num_threads(threads)
        return threads

    try:
        yield adapt
    finally:
        numba.set_num_threads(ceiling)
