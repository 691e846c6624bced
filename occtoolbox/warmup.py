"""Compile every numba kernel ahead of the first real run (``occtoolbox warmup``).

The kernels are compiled on first use and kept in numba's on-disk cache, in occtoolbox's user cache
folder (:mod:`occtoolbox.core.kernel_cache`; ``NUMBA_CACHE_DIR`` where that is set). The first run
after ``pip install`` therefore pays for the compilation of every kernel it touches. ``warm_up``
touches them all once, on small problems, so that the first ``solve``, ``check`` or study after it
only loads them. It solves a coarse copy of the paper's segment with both schemes and both HJB
solvers, evaluates U on one grid and on two, flies a closed loop with both lookups, and simulates
the intercept with the compiled supervisor and with one driven from Python. Grids this small would
build their chains with numpy; the chain kernels are forced, as a large grid would use them.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable

import numpy as np

#: The coarse paper segment the kernels are compiled on (36 x 24 x 24 = 20,736 states): above the
#: sizes where the solvers switch to their parallel and multilevel kernels, and a second per solve
#: once they are compiled.
COARSE_AXES = {"r": 36, "phi": 15.0, "alpha": 15.0}


def _coarse_paper(scheme: dict):
    from occtoolbox.definition.problem_file import problem_from_dict, read_toml
    from occtoolbox.problems import path

    data = read_toml(path("multi_vehicle_intercept.toml"))
    data["axis"][0]["n"] = COARSE_AXES["r"]
    for axis in data["axis"][1:]:
        axis["step"] = COARSE_AXES[axis["name"]]
    data["target"]["phi"], data["target"]["alpha"] = [-15, 15], [-30, 30]
    data["scheme"] = scheme
    data["solver"] = {k: v for k, v in data.get("solver", {}).items() if k in ("hjb", "tol")}
    return problem_from_dict(data, f"warmup ({scheme.get('name', scheme.get('accuracy'))})")


@contextlib.contextmanager
def _chain_kernels_forced():
    """Build chains with the numba kernels whatever the grid's size (they serve large grids)."""
    from occtoolbox.chains import chain

    saved = chain.KERNEL_BUILD_MIN
    chain.KERNEL_BUILD_MIN = 0
    try:
        yield
    finally:
        chain.KERNEL_BUILD_MIN = saved


class _CompileRecorder:
    """Counts numba's compile events (a cache load is one too) and the seconds of the outermost
    ones: a kernel that calls another compiles it inside its own event."""

    def __init__(self):
        from numba.core import event

        recorder = self

        class Listener(event.Listener):
            def on_start(self, ev):
                if recorder._depth == 0:
                    recorder._started = time.perf_counter()
                recorder._depth += 1

            def on_end(self, ev):
                recorder._depth -= 1
                recorder.events += 1
                if recorder._depth == 0:
                    recorder.seconds += time.perf_counter() - recorder._started

        self.events, self.seconds, self._depth, self._started = 0, 0.0, 0, 0.0
        self._listener, self._event = Listener(), event

    def __enter__(self):
        self._event.register("numba:compile", self._listener)
        return self

    def __exit__(self, *exc):
        self._event.unregister("numba:compile", self._listener)


def _stages() -> list[tuple[str, Callable[[], object]]]:
    from occtoolbox.intercept.scenario import Pose, Scenario, SimulationOptions
    from occtoolbox.intercept.simulate import simulate
    from occtoolbox.solving.segment import solve_segment
    from occtoolbox.supervision.supervisor import SwitchingSupervisor
    from occtoolbox.verification.closed_loop import closed_loop, sample_states

    made = {}

    def solve(name, scheme, method):
        def run():
            with _chain_kernels_forced():
                problem = _coarse_paper(scheme)
                made[name] = solve_segment(problem, method=method)[0]
        return run

    def check():
        controller = made["upwind"]
        states = sample_states(controller, 2, 0)
        for lookup in ("nearest", "linear"):
            closed_loop(controller, states, runs=8, dt=1.0, lookup=lookup, seed_=0)

    def intercept():
        from occtoolbox.problems import path

        controller = made["upwind"]
        vehicles = (Pose(-100.0, 0.0, np.pi), Pose(150.0, 50.0, 0.5))
        scenario = Scenario(path("multi_vehicle_intercept.toml"), Pose(0.0, 0.0, 0.0), vehicles,
                            simulation=SimulationOptions(runs=4, max_time=200.0))
        simulate(controller, scenario)  # the compiled supervisor
        simulate(controller, scenario, supervisor=SwitchingSupervisor(p=scenario.p))  # from Python

    return [
        ("upwind chain, policy iteration, one-grid U", solve("upwind", {"accuracy": "fast"}, "mca-pi")),
        ("upwind chain, value iteration", solve("vi", {"accuracy": "fast"}, "mca-vi")),
        ("semi-Lagrangian chain, two-grid U, derived margins", solve("accurate", {"accuracy": "accurate"},
                                                                      "mca-pi")),
        ("closed loop, nearest and linear lookups", check),
        ("intercept simulator and supervisor", intercept),
    ]


def warm_up(progress: bool = True) -> dict:
    """Compile (or load from numba's cache) every kernel a run needs; returns what it did.

    Returns
    -------
    dict
        ``stages``: per stage, its seconds and numba compile events; ``seconds`` in all;
        ``compile_events`` and ``compile_seconds``: numba's, in all (a later warm-up only loads
        them, so its events are cache loads and take a fraction of the time).
    """
    import sys
    import warnings

    from occtoolbox.errors import AccuracyWarning

    start = time.perf_counter()
    stages = {}
    with _CompileRecorder() as total, warnings.catch_warnings():
        # the coarse grids are far from accurate: that is not what is warmed up
        warnings.simplefilter("ignore", AccuracyWarning)
        for name, run in _stages():
            events, seconds = total.events, total.seconds
            t0 = time.perf_counter()
            run()
            stages[name] = {"seconds": round(time.perf_counter() - t0, 2),
                            "compile_events": total.events - events,
                            "compile_seconds": round(total.seconds - seconds, 2)}
            if progress:
                print(f"warmup  {name}: {stages[name]['seconds']:.1f} s", file=sys.stderr)
    return {"stages": stages, "seconds": round(time.perf_counter() - start, 2),
            "compile_events": total.events, "compile_seconds": round(total.seconds, 2)}
