"""Studies of the intercept at scale: parameter sweeps and scenario ensembles, run on Dask.

A study file (``problems/studies/*.toml``) names a base scenario, the axes of a sweep and how each
draw's scenario is made. Every combination of axis values is a *cell*; every cell runs the same
``draws`` scenarios (common random numbers across cells), each with ``runs`` Monte Carlo runs in
both modes, switching and not (common random numbers across modes). A cell is one Dask task; its
rows are written atomically to ``OUT/cells/`` as soon as it finishes, so a study stopped at any
point (Ctrl-C, ``kill -9``) restarts with ``--resume`` and computes only the missing cells. Each
distinct segment problem (by hash) is solved once per study, saved in ``OUT/controllers/`` and
shared by every cell that needs it.

Seeds depend only on the study's seed and the draw, never on the worker, the order or the number of
workers, so the final table is the same for any cluster.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import re
import signal
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from occtoolbox.core._io import dumps, write_atomic
from occtoolbox.core.checks import integer
from occtoolbox.core.progress import Progress
from occtoolbox.definition.problem_file import check_keys, number, problem_from_dict, read_toml
from occtoolbox.errors import (
    ArgumentError,
    MissingDependencyError,
    OcctError,
    OutputExistsError,
    OutputPathError,
    ProblemFileError,
    UnusableResultError,
    warn_caller,
)

from .scenario import MIN_STEPS, Pose, Scenario, load_scenario
from .study_figures import FIGURES, draw_all, draw_ratios

STUDY_KEYS = {"name", "description", "base", "draws", "runs", "seed", "axes", "scenario"}
#: Axes a study may sweep, besides ``parameters.<name>`` of the segment problem.
PLAIN_AXES = {"p", "threshold", "lookup", "dt", "vehicles"}
SCENARIO_KEYS = {"vehicles", "r", "bearing_deg", "heading_deg", "conditions", "vehicle"}
VEHICLE_KEYS = {"r", "bearing_deg", "heading_deg"}
CONDITIONS = ("one_inside_rmax", "first_outside_rmax")
DISTRIBUTIONS = ("uniform", "fixed")
#: Scenario draws tried per accepted one before a condition is called impossible.
MAX_REJECTIONS = 10_000
#: Set to a file path, this makes the first cell task that finds the file absent create it and kill
#: its own worker process: the fault-injection hook of tests/test_study.py (Dask must retry it).
FAULT_ONCE_ENV = "OCCTOOLBOX_STUDY_FAULT_ONCE"
#: Draws per task: a cell with more draws is split, so that one big cell (the 1000-draw ensemble)
#: still spreads over the workers. Fixed, not sized to the cluster, so that a study resumed on
#: another number of workers finds the same pieces.
DRAWS_PER_TASK = 25
#: Tasks kept in flight per worker: enough that no worker waits for the driver.
TASKS_PER_WORKER = 4
#: A study's name names its default output folder (``occtoolbox-study-<name>``), so it is one plain
#: folder name: no separators, no leading dot, short enough for any file system.
NAME_PATTERN = re.compile(r"[\w+-][\w .+-]{0,79}")
#: Where a resumed study moves the files of its folder that are not its own (stray, damaged or
#: another study's cells and controllers), so that nothing is deleted and nothing is merged.
SET_ASIDE = "set-aside"


# --------------------------------------------------------------------------- the study file
@dataclass(frozen=True)
class Distribution:
    """A scalar distribution of a study file: ``{uniform = [lo, hi]}`` or ``{fixed = value}``."""

    kind: str
    args: tuple[float, ...]

    def sample(self, rng: np.random.Generator) -> float:
        if self.kind == "fixed":
            return self.args[0]
        return float(rng.uniform(*self.args))


@dataclass(frozen=True)
class ScenarioDistribution:
    """How a draw places the vehicles around the pursuer (origin, heading 0): per vehicle a range r,
    a bearing and a heading (degrees), and conditions every accepted draw meets."""

    vehicles: tuple[tuple[Distribution, Distribution, Distribution], ...]
    conditions: tuple[str, ...] = ()


@dataclass(frozen=True)
class StudySpec:
    """A parsed study file: the base scenario, the axes, the draws and where they come from."""

    name: str
    source: str
    base: Scenario
    axes: tuple[tuple[str, tuple], ...]
    draws: int
    runs: int
    seed: int
    distribution: ScenarioDistribution | None = None
    problem_data: Mapping = field(default_factory=dict)

    def __repr__(self) -> str:
        axes = ", ".join(f"{n} x{len(v)}" for n, v in self.axes) or "no axes"
        return (f"StudySpec({self.name!r}: {len(self.cells())} cells ({axes}), {self.draws} draws x "
                f"{self.runs} runs per mode)")

    def cells(self) -> list[dict]:
        """Every combination of axis values, in file order (the last axis fastest)."""
        names = [n for n, _ in self.axes]
        return [dict(zip(names, values, strict=True))
                for values in itertools.product(*(v for _, v in self.axes))]

    def digest(self) -> str:
        """What determines the results: the file's content and the base files it reads."""
        payload = {"axes": [[n, list(v)] for n, v in self.axes], "draws": self.draws,
                   "runs": self.runs, "seed": self.seed, "problem": self.problem_data,
                   "base": _scenario_record(self.base),
                   "distribution": None if self.distribution is None else repr(self.distribution)}
        return hashlib.sha256(dumps(payload, sort_keys=True).encode()).hexdigest()[:16]

    def with_sizes(self, runs: int | None = None, draws: int | None = None) -> StudySpec:
        """The same study with ``runs`` and ``draws`` overridden (``--runs``, ``--draws``)."""
        return replace(self, runs=self.runs if runs is None else integer("runs", runs, minimum=2),
                       draws=self.draws if draws is None else integer("draws", draws, minimum=1))


def _scenario_record(scenario: Scenario) -> dict:
    return {"pursuer": [scenario.pursuer.x, scenario.pursuer.y, scenario.pursuer.heading],
            "vehicles": [[v.x, v.y, v.heading] for v in scenario.vehicles], "p": scenario.p,
            "threshold": scenario.threshold, "dt": scenario.simulation.dt,
            "lookup": scenario.simulation.lookup, "max_time": scenario.simulation.max_time}


def _distribution(path, key, value) -> Distribution:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return Distribution("fixed", (number(path, key, value),))
    if not isinstance(value, dict) or len(value) != 1 or next(iter(value)) not in DISTRIBUTIONS:
        raise ProblemFileError(path, key, "expected a number or one of {uniform = [lo, hi]}, "
                               "{fixed = value}")
    kind, args = next(iter(value.items()))
    if kind == "fixed":
        return Distribution("fixed", (number(path, f"{key}.fixed", args),))
    if not (isinstance(args, list) and len(args) == 2):
        raise ProblemFileError(path, f"{key}.uniform", "expected [lo, hi]")
    lo, hi = (number(path, f"{key}.uniform", a) for a in args)
    if not lo < hi:
        raise ProblemFileError(path, f"{key}.uniform", f"needs lo < hi, got [{lo:g}, {hi:g}]")
    return Distribution("uniform", (lo, hi))


def _scenario_distribution(path, table) -> ScenarioDistribution:
    if not isinstance(table, dict):
        raise ProblemFileError(path, "scenario", "expected a table")
    check_keys(path, "scenario", table, SCENARIO_KEYS)
    count = table.get("vehicles")
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ProblemFileError(path, "scenario.vehicles", "must be a positive integer")
    shared = {k: _distribution(path, f"scenario.{k}", table[k]) for k in VEHICLE_KEYS if k in table}
    own = table.get("vehicle", [])
    if not isinstance(own, list) or len(own) > count:
        raise ProblemFileError(path, "scenario.vehicle", f"give at most {count} [[scenario.vehicle]] "
                               "tables, one per vehicle in order")
    vehicles = []
    for i in range(count):
        entry = own[i] if i < len(own) else {}
        if not isinstance(entry, dict):
            raise ProblemFileError(path, f"scenario.vehicle[{i}]", "expected a table")
        check_keys(path, f"scenario.vehicle[{i}]", entry, VEHICLE_KEYS)
        parts = []
        for k in ("r", "bearing_deg", "heading_deg"):
            if k in entry:
                parts.append(_distribution(path, f"scenario.vehicle[{i}].{k}", entry[k]))
            elif k in shared:
                parts.append(shared[k])
            else:
                raise ProblemFileError(path, f"scenario.{k}", f"missing for vehicle {i}; give it in "
                                       "[scenario] or in that vehicle's [[scenario.vehicle]]")
        if parts[0].args[0] <= 0:  # the lowest range a draw can take
            raise ProblemFileError(path, f"scenario.vehicle[{i}].r", "ranges must be positive")
        vehicles.append(tuple(parts))
    conditions = table.get("conditions", [])
    if not isinstance(conditions, list) or any(c not in CONDITIONS for c in conditions):
        raise ProblemFileError(path, "scenario.conditions", f"expected a list of {list(CONDITIONS)}")
    return ScenarioDistribution(tuple(vehicles), tuple(conditions))


def _axis_values(path, name: str, values, problem_params) -> tuple:
    key = f"axes.{name}"
    if not isinstance(values, list) or not values:
        raise ProblemFileError(path, key, "expected a non-empty list of values")
    if name.startswith("parameters."):
        param = name.removeprefix("parameters.")
        if param not in problem_params:
            raise ProblemFileError(path, key, f"the segment problem has no parameter {param!r}; its "
                                   f"parameters are {sorted(problem_params)}")
        return tuple(v if isinstance(v, str) else number(path, key, v) for v in values)
    if name not in PLAIN_AXES:
        raise ProblemFileError(path, key, f"unknown axis; use one of {sorted(PLAIN_AXES)} or "
                               "parameters.<name> of the segment problem")
    if name == "lookup":
        if any(v not in ("nearest", "linear") for v in values):
            raise ProblemFileError(path, key, "values must be 'nearest' or 'linear'")
        return tuple(values)
    if name == "vehicles":
        if any(isinstance(v, bool) or not isinstance(v, int) or v < 1 for v in values):
            raise ProblemFileError(path, key, "values must be positive integers")
        return tuple(values)
    out = tuple(number(path, key, v) for v in values)
    if name == "p" and any(not 0 < v < 1 for v in out):
        raise ProblemFileError(path, key, "p must lie in (0, 1)")
    if name == "threshold" and any(v < 0 for v in out):
        raise ProblemFileError(path, key, "thresholds are >= 0 (0: no threshold)")
    if name == "dt" and any(v <= 0 for v in out):
        raise ProblemFileError(path, key, "dt must be positive")
    return out


def load_study(path: str | Path) -> StudySpec:
    """Parse a study file; every mistake names the file, the key and the fix."""
    if not isinstance(path, str | Path):
        raise ArgumentError(f"load_study needs the path of a study file, got {type(path).__name__}")
    path = Path(path)
    data = read_toml(path)
    check_keys(path, "", data, STUDY_KEYS)
    if "base" not in data or not isinstance(data["base"], str):
        raise ProblemFileError(path, "base", "missing: the base scenario file, relative to this file")
    base_path = (path.parent / data["base"]).resolve()
    if not base_path.is_file():
        raise ProblemFileError(path, "base", f"{base_path} does not exist; fix the relative path")
    base = load_scenario(base_path)
    if base.vehicle_problems:
        raise ProblemFileError(path, "base", "a study sweeps one segment problem; its base scenario "
                               "must not give each vehicle its own problem file")
    problem_data = read_toml(base.problem)
    problem_params = problem_data.get("parameters", {})
    sizes = {}
    for key, default, low in (("draws", 1, 1), ("runs", base.simulation.runs, 2), ("seed", 0, 0)):
        value = data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ProblemFileError(path, key, f"must be an integer >= {low}")
        sizes[key] = value
    axes_table = data.get("axes", {})
    if not isinstance(axes_table, dict):
        raise ProblemFileError(path, "axes", "expected a table of lists")
    flat = {}
    for name, values in axes_table.items():
        if name == "parameters" and isinstance(values, dict):
            # parameters.sigma = [...] unquoted is TOML for a table {sigma = [...]}: the same axis
            flat.update({f"parameters.{param}": v for param, v in values.items()})
        else:
            flat[name] = values
    axes = tuple((name, _axis_values(path, name, values, problem_params))
                 for name, values in flat.items())
    max_time = base.simulation.max_time
    for name, values in axes:
        if name == "dt" and any(v > max_time / MIN_STEPS for v in values):
            raise ProblemFileError(path, "axes.dt", f"a dt above the base scenario's max_time "
                                   f"({max_time:g}) leaves no time step, so no run could be "
                                   "captured; use values of at most max_time")
    distribution = None
    if "scenario" in data:
        distribution = _scenario_distribution(path, data["scenario"])
    elif any(name == "vehicles" for name, _ in axes):
        raise ProblemFileError(path, "axes.vehicles", "sweeping the number of vehicles needs a "
                               "[scenario] distribution to draw them from")
    name = data.get("name", path.stem)
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ProblemFileError(path, "name", f"{name!r} cannot name a folder: use at most 80 letters, "
                               "digits, spaces or ._+- (no '/' and no leading dot); it names the "
                               "default output folder occtoolbox-study-<name>")
    return StudySpec(name, str(path), base, axes, sizes["draws"], sizes["runs"], sizes["seed"],
                     distribution, problem_data)


# --------------------------------------------------------------------------- one cell
def cell_problem(spec: StudySpec, cell: Mapping):
    """The segment problem of a cell: the base scenario's, with the cell's ``parameters.*``."""
    data = json.loads(json.dumps(spec.problem_data))  # a deep copy of plain data
    for name, value in cell.items():
        if name.startswith("parameters."):
            data.setdefault("parameters", {})[name.removeprefix("parameters.")] = value
    return problem_from_dict(data, spec.base.problem)


def _draw_scenario(spec: StudySpec, cell: Mapping, draw: int, controller) -> tuple[Scenario, int]:
    """The scenario of one draw, the same in every cell (its seed is the study's and the draw's),
    and how many draws the conditions rejected first."""
    base = spec.base
    options = replace(base.simulation, runs=spec.runs, record_run=None,
                      seed=int(np.random.SeedSequence([spec.seed, draw, 1]).generate_state(1)[0]),
                      dt=float(cell.get("dt", base.simulation.dt)),
                      lookup=cell.get("lookup", base.simulation.lookup))
    threshold = cell.get("threshold", base.threshold)
    threshold = None if threshold in (None, 0, 0.0) else float(threshold)
    scenario = replace(base, p=float(cell.get("p", base.p)), threshold=threshold, simulation=options,
                       switching=True)
    if spec.distribution is None:
        return scenario, 0
    count = int(cell.get("vehicles", len(spec.distribution.vehicles)))
    # a 'vehicles' axis beyond [scenario] vehicles draws the extra ones from the last law
    laws = [spec.distribution.vehicles[min(i, len(spec.distribution.vehicles) - 1)]
            for i in range(count)]
    rng = np.random.default_rng(np.random.SeedSequence([spec.seed, draw, 0]))
    r_max = controller.grid.axes[0].hi
    for rejected in range(MAX_REJECTIONS):
        poses, relative = [], []
        for r_law, bearing_law, heading_law in laws:
            r = r_law.sample(rng)
            bearing = math.radians(bearing_law.sample(rng))
            heading = math.radians(heading_law.sample(rng))
            poses.append(Pose(r * math.cos(bearing), r * math.sin(bearing), heading))
            relative.append((r, bearing, heading))
        if _accepted(spec.distribution.conditions, relative, r_max, controller):
            # drawn geometry is relative to a pursuer at the origin heading east
            return replace(scenario, pursuer=Pose(0.0, 0.0, 0.0), vehicles=tuple(poses)), rejected
    raise ArgumentError(f"{spec.source}: no draw in {MAX_REJECTIONS:,} met the conditions "
                        f"{list(spec.distribution.conditions)}; widen the [scenario] ranges")


def _accepted(conditions, relative, r_max, controller) -> bool:
    inside = [r <= r_max for r, _, _ in relative]
    if "one_inside_rmax" in conditions and sum(inside) != 1:
        return False
    if "first_outside_rmax" in conditions:
        # the supervisor's first choice: argmin U over the vehicles, from the pursuer at the origin
        x = np.array([[r, _wrap(b), _wrap(h)] for r, b, h in relative]).T
        if controller.grid.ndim >= 4:  # a speed segment: the pursuer starts at v_A
            x = np.vstack([x, np.full(x.shape[1], float(controller.problem.sde.params["v_A"]))])
        if controller.grid.ndim == 5:  # correlated steering: judged at the mean turn rate, 0
            x = np.vstack([x, np.zeros(x.shape[1])])
        first = int(np.argmin(controller.expected_time(x)))
        if inside[first]:
            return False
    return True


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def pieces(spec: StudySpec) -> list[tuple[int, int, int]]:
    """The study's tasks: ``(cell, first draw, end draw)``, at most :data:`DRAWS_PER_TASK` draws each."""
    return [(i, lo, min(lo + DRAWS_PER_TASK, spec.draws))
            for i in range(len(spec.cells())) for lo in range(0, spec.draws, DRAWS_PER_TASK)]


def _piece_file(out: Path, piece: tuple[int, int, int]) -> Path:
    return out / "cells" / f"cell-{piece[0]:05d}-{piece[1]:07d}.parquet"


def run_cell(spec: StudySpec, index: int, cell: Mapping, controller, threads: int = 0,
             draws: tuple[int, int] | None = None) -> list[dict]:
    """Rows of one cell (or of its draws ``[lo, hi)``): per draw and mode, the mean capture time,
    its CI, switches and misses."""
    fault = os.environ.get(FAULT_ONCE_ENV)
    if fault and not os.path.exists(fault):
        Path(fault).write_text(str(os.getpid()))
        os.kill(os.getpid(), signal.SIGKILL)  # a worker dying mid-task, as kill -9 leaves it
    return _cell_rows(spec, index, cell, controller, threads, draws)


def _timed_cell(*args) -> tuple[list[dict], float]:
    """:func:`run_cell` and its seconds inside the worker: the driver sums them into the study's
    ``compute`` stage, so that Dask's own cost is ``tasks`` against ``compute`` in the same run."""
    start = time.perf_counter()
    rows = run_cell(*args)
    return rows, time.perf_counter() - start


def _cell_rows(spec: StudySpec, index: int, cell: Mapping, controller, threads: int,
               draws: tuple[int, int] | None) -> list[dict]:
    from .simulate import simulate

    if threads:
        import numba

        numba.set_num_threads(max(1, min(threads, numba.config.NUMBA_NUM_THREADS)))
    rows = []
    for draw in range(*(draws or (0, spec.draws))):
        scenario, rejected = _draw_scenario(spec, cell, draw, controller)
        for mode, switching in (("switching", True), ("no_switching", False)):
            result = simulate(controller, replace(scenario, switching=switching))
            mean, (lo, hi) = result.mean_time()
            first = int(result.log.initial_active[0])  # every run starts from the same state
            rows.append({
                "cell": index, "draw": draw, "mode": mode,
                **{f"in_{k}": v for k, v in cell.items()},
                "p": scenario.p, "threshold": scenario.threshold or 0.0,
                "vehicles": len(scenario.vehicles), "dt": scenario.simulation.dt,
                "lookup": result.lookup, "runs": scenario.simulation.runs,
                "seed": scenario.simulation.seed, "rejected_draws": rejected,
                "mean_time": mean, "ci_lo": lo, "ci_hi": hi,
                "mean_switches": float(result.switches.mean()),
                "max_switches": int(result.switches.max()),
                "zero_switch_fraction": float(np.mean(result.switches == 0)),
                "switch_counts": np.bincount(result.switches).tolist(),
                "uncaptured": result.uncaptured,
                "first_active": first,
                "first_active_r": float(np.hypot(scenario.vehicles[first].x,
                                                 scenario.vehicles[first].y)),
            })
    return rows


def segment_controller(definition: Mapping, source: str, path: str):
    """A study's controller of one segment: read from ``path`` when a valid file is there (a resumed
    study, or a recomputation after a worker was lost), else from the user's controller cache of
    the worker's machine, solved and cached there if it is missing (so a segment is solved once,
    not once per study)."""
    from occtoolbox.errors import ControllerFileError
    from occtoolbox.solving.cache import cached_controller
    from occtoolbox.solving.segment import SegmentController

    problem = problem_from_dict(definition, source)
    if os.path.isfile(path):
        try:
            return SegmentController.load(path, problem=problem)
        except ControllerFileError:
            pass  # stale or damaged: take the cache's or solve again; the driver replaces the file
    return cached_controller(problem)[0]  # raises UnusableResultError for an unusable solve


# --------------------------------------------------------------------------- the engine
@dataclass(frozen=True)
class StudyResult:
    """Where a study's files are and what it found."""

    out: Path
    summary: dict

    def __repr__(self) -> str:
        s = self.summary
        return (f"StudyResult({s['name']!r}: {s['cells']} cells, {s['rows']} rows, "
                f"{'complete' if s['complete'] else 'incomplete'}, {s['seconds']:.1f} s, in "
                f"{str(self.out)!r})")

    def table(self):
        """The results as a pyarrow Table (``results.parquet``)."""
        import pyarrow.parquet as pq

        return pq.read_table(self.out / "results.parquet")


def _need_study_extra() -> None:
    import importlib.util

    for module in ("distributed", "pyarrow"):
        if importlib.util.find_spec(module) is None:
            raise MissingDependencyError(f"studies need {module}, which is not installed; install "
                                         "them with pip install 'occtoolbox[study]'")


#: Keys of a cell file's parquet metadata: what makes it this study's piece, read on --resume.
DIGEST_KEY, PIECE_KEY = b"occtoolbox.study", b"occtoolbox.piece"


def _write_rows(path: Path, rows: list[dict], digest: str, piece: tuple[int, int, int]) -> None:
    """Write one piece's rows atomically, with the study digest and the piece in the file, so that
    a resumed study recognises its cells by content, not by name."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pylist(rows).replace_schema_metadata(
        {DIGEST_KEY: digest.encode(), PIECE_KEY: json.dumps(list(piece)).encode()})
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        pq.write_table(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:  # disk full: one line; the cells written so far stay, for --resume
        raise OutputPathError(f"writing {path} failed ({exc.strerror or exc}); the cells written "
                              "before it are kept: free space and rerun with --resume") from None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _cell_fault(path: Path, piece: tuple[int, int, int] | None, digest: str) -> str | None:
    """Why the file at ``path`` in ``cells/`` is not the finished ``piece`` of this study, or None."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    if piece is None:
        return "its name is no piece of this study"
    try:
        table = pq.read_table(path)
    except (pa.ArrowException, OSError) as exc:
        return f"it cannot be read as parquet: {str(exc).splitlines()[0].split('. ')[0][:160]}"
    meta = table.schema.metadata or {}
    if meta.get(DIGEST_KEY) != digest.encode():
        return "it was written by another study, or by an older occtoolbox"
    if meta.get(PIECE_KEY) != json.dumps(list(piece)).encode():
        return "it holds another piece than its name says"
    cell, lo, hi = piece
    try:
        cells, draws = table.column("cell").to_pylist(), table.column("draw").to_pylist()
    except KeyError:
        return "it has no cell or draw column"
    if set(cells) != {cell} or sorted(draws) != sorted(2 * list(range(lo, hi))):
        return f"its rows are not cell {cell}'s draws {lo} to {hi - 1}, each in both modes"
    return None


def _set_aside(out: Path, path: Path, reason: str, notes: list[str]) -> None:
    """Move ``path`` (under ``out``) into ``out/set-aside/``, never over another file, and say why."""
    folder = out / SET_ASIDE / path.parent.relative_to(out)
    folder.mkdir(parents=True, exist_ok=True)
    target, n = folder / path.name, 1
    while target.exists():
        target, n = folder / f"{path.name}.{n}", n + 1
    os.replace(path, target)
    notes.append(f"set aside {path.relative_to(out)} ({reason}): moved to {target.relative_to(out)}")


def _resumable_cells(out: Path, spec: StudySpec, notes: list[str]) -> set[Path]:
    """The finished pieces in ``out/cells``; every other file there is set aside, so that a resumed
    table equals an uninterrupted one."""
    expected = {_piece_file(out, piece): piece for piece in pieces(spec)}
    digest = spec.digest()
    done = set()
    for path in sorted((out / "cells").iterdir()) if (out / "cells").is_dir() else ():
        if path.name.startswith(".") and path.name.endswith(".tmp"):
            path.unlink()  # our own half-written piece of a killed run
            continue
        fault = (f"{path.name} is a folder" if path.is_dir()
                 else _cell_fault(path, expected.get(path), digest))
        if fault:
            _set_aside(out, path, fault, notes)
        else:
            done.add(path)
    return done


def _read_marker(marker: Path, notes: list[str]) -> dict | None:
    """``study.json``, or None (said in ``notes``) where it is damaged: the cells carry their own
    digest, so a resume needs it only to tell another study's folder from this one's."""
    try:
        record = json.loads(marker.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        notes.append(f"{marker.name} was damaged ({exc}); rewritten, and each cell checked by the "
                     "study digest it carries")
        return None
    return record if isinstance(record, dict) else None


def _prepare_out(out: Path, spec: StudySpec, resume: bool, overwrite: bool,
                 notes: list[str]) -> set[Path]:
    """Create or check the output folder; returns the files of the pieces already done."""
    marker = out / "study.json"
    record = {"name": spec.name, "source": spec.source, "digest": spec.digest(),
              "cells": len(spec.cells())}
    try:
        return _prepare_folder(out, marker, record, spec, resume, overwrite, notes)
    except OSError as exc:
        if isinstance(exc, OcctError):
            raise
        raise OutputPathError(f"cannot write the study folder {out} ({exc.strerror or exc}); give "
                              "another --out") from None


def _prepare_folder(out: Path, marker: Path, record: dict, spec: StudySpec, resume: bool,
                    overwrite: bool, notes: list[str]) -> set[Path]:
    if out.exists() and not out.is_dir():
        raise OutputPathError(f"{out} is a file; a study writes a folder: give another --out")
    if out.exists() and any(out.iterdir()):
        if not marker.is_file():  # a folder of the user's, never cleared, even with --force
            raise OutputExistsError(f"{out} is not empty and holds no study (no study.json); "
                                    "choose another --out")
        old = _read_marker(marker, notes) if resume else None
        started = any((out / "cells").glob("cell-*.parquet")) if (out / "cells").is_dir() else False
        if resume:
            if old is not None and old.get("digest") != record["digest"] and started:
                raise OutputExistsError(f"{out} holds the results of another study (or of this one "
                                        "with other runs, draws or files); choose another --out")
            done = _resumable_cells(out, spec, notes)
            (out / "controllers").mkdir(exist_ok=True)
            write_atomic(marker, dumps(record, indent=2).encode(), overwrite=True)
            return done
        if started and not overwrite:
            raise OutputExistsError(f"{out} is not empty; pass --resume to finish the study it "
                                    "holds, --force to start it again, or another --out")
        # a study's own folder, to start again (--force), or one whose start failed before any
        # cell was done: that needs no --force, and its controllers are checked by hash on use
        for sub in ("cells", "controllers") if overwrite else ():
            for path in (out / sub).glob("*") if (out / sub).is_dir() else ():
                if path.is_file():
                    path.unlink()
    (out / "cells").mkdir(parents=True, exist_ok=True)
    (out / "controllers").mkdir(exist_ok=True)
    write_atomic(marker, dumps(record, indent=2).encode(), overwrite=True)
    return set()


def run_study(spec: StudySpec, client=None, out: str | Path = "occtoolbox-study", resume: bool = False,
              overwrite: bool = False, workers: int | None = None, progress: bool = False
              ) -> StudyResult:
    """Run every missing cell of ``spec`` on Dask and write ``results.parquet``, ``summary.json`` and
    the figures into ``out``.

    Parameters
    ----------
    client : distributed.Client, optional
        An existing cluster's client (``--scheduler``). Without one a LocalCluster of processes is
        started, ``workers`` of them (default, and at most: one per core), each with one Dask
        thread and its share of the cores for numba.
    resume : bool
        Keep the cells ``out`` already holds (from an interrupted run of the same study). Each is
        recognised by the study digest and piece written in it; any other file in ``cells/`` or
        ``controllers/`` is moved to ``set-aside/`` and recomputed (the summary's ``resume_notes``).
    overwrite : bool
        Start again in a non-empty ``out`` that holds a study.
    """
    plan = prepare_study(spec, out, resume, overwrite, workers)
    import dask
    from distributed import Client, LocalCluster, as_completed

    out, cells, hashes, problems, done, notes = (plan[k] for k in (
        "out", "cells", "hashes", "problems", "done", "notes"))
    start = time.perf_counter()
    stages = {}
    own = client is None
    cluster = None
    try:
        if own:
            n = _local_workers(workers)
            # no dashboard, so the workers' statistical profiler serves nobody; it samples the
            # compute thread every 10 ms and cost 5-17% of the cells' time on 2 cores
            with dask.config.set({"distributed.worker.profile.enabled": False}):
                cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                       dashboard_address=None)
            client = Client(cluster)
            threads = max(1, (os.cpu_count() or 1) // n)
        else:
            threads = 1  # an external cluster sizes its own workers
        stages["cluster"] = time.perf_counter() - start
        every = pieces(spec)
        todo = [piece for piece in every if _piece_file(out, piece) not in done]
        needed = {hashes[piece[0]] for piece in todo}
        swept = {hashes[i]: {k: v for k, v in sorted(cell.items()) if k.startswith("parameters.")}
                 for i, cell in enumerate(cells)}
        controllers = _controllers(spec, {h: problems[h] for h in needed}, out, client, notes, swept)
        stages["segments"] = time.perf_counter() - start - stages["cluster"]
        if todo:
            _warm_up(client, spec, cells[todo[0][0]], controllers[hashes[todo[0][0]]], threads)
        stages["warm_up"] = (time.perf_counter() - start - stages["cluster"]
                             - stages["segments"])
        futures = {}
        digest = spec.digest()

        def submit(piece: tuple[int, int, int]):
            i, lo, hi = piece
            future = client.submit(_guarded, _timed_cell, spec, i, cells[i], controllers[hashes[i]],
                                   threads, (lo, hi), key=f"cell-{i}-{lo}-{digest}", pure=False)
            futures[future] = piece
            return future

        # a bounded window of tasks in flight, topped up as each finishes: a study of a million
        # draws starts at once (its first progress within one task's time) instead of spending
        # minutes submitting 10^5 tasks, and the scheduler holds a few per worker, not all
        queue = iter(todo)
        window = TASKS_PER_WORKER * max(1, len(client.scheduler_info()["workers"]))
        running = as_completed([submit(piece) for piece in itertools.islice(queue, window)])
        bar = Progress(f"study {spec.name}", progress, quantity="tasks done")
        finished = len(every) - len(todo)
        compute = 0.0
        for future in running:
            piece = futures.pop(future)
            rows, seconds = _unguarded(future.result())
            _write_rows(_piece_file(out, piece), rows, digest, piece)
            following = next(queue, None)
            if following is not None:
                running.add(submit(following))
            compute += seconds
            finished += 1
            elapsed = time.perf_counter() - start
            rate = (finished - len(every) + len(todo)) / max(elapsed, 1e-9)
            eta = (len(every) - finished) / rate if rate > 0 else math.inf
            bar.update(finished, float(finished), f"of {len(every)}, ETA {eta:.0f} s")
        bar.close(finished, float(finished), f"of {len(every)}")
        stages["tasks"] = time.perf_counter() - start - sum(stages.values())
        stages["compute"] = compute  # summed over workers, inside the tasks
    finally:
        if own:
            if client is not None:
                client.close()
            if cluster is not None:
                cluster.close()
    return _finish(spec, out, time.perf_counter() - start, stages, notes)


def _check_sizes(spec: StudySpec, cells: list[dict]) -> None:
    """Every cell's Monte Carlo fits, checked here before any task, not found out inside one."""
    from .simulate import check_size

    base = spec.base
    default_vehicles = (len(spec.distribution.vehicles) if spec.distribution is not None
                        else len(base.vehicles))
    for cell in cells:
        options = replace(base.simulation, dt=float(cell.get("dt", base.simulation.dt)))
        check_size(spec.runs, int(cell.get("vehicles", default_vehicles)), options.steps)


def prepare_study(spec: StudySpec, out: str | Path, resume: bool = False, overwrite: bool = False,
                  workers: int | None = None) -> dict:
    """Everything :func:`run_study` checks and prepares before it starts a cluster: the arguments,
    every cell's sizes and swept values, and the output folder (made, or checked and resumed).

    Returns ``out``, ``cells``, ``hashes`` (each cell's segment), ``problems`` (by hash), ``done``
    (the finished pieces' files) and ``notes`` (what a resume set aside). Every refusal is an
    occtoolbox error, raised before any folder is made (tests/test_fuzz.py tries its arguments).
    """
    if not isinstance(spec, StudySpec):
        raise ArgumentError(f"spec must be a StudySpec (load_study(path) reads a study file), got "
                            f"{type(spec).__name__}")
    if workers is not None:
        workers = integer("workers", workers, minimum=1, maximum=1024)
    if not isinstance(out, str | Path):
        raise ArgumentError(f"out must be a folder path, got {type(out).__name__}")
    _need_study_extra()
    out = Path(out)
    cells = spec.cells()
    _check_sizes(spec, cells)
    hashes, problems = _segments(spec, dict(enumerate(cells)))  # every swept value checked first
    notes: list[str] = []
    done = _prepare_out(out, spec, resume, overwrite, notes)
    if resume:
        _check_controller_files(out, notes)
    return {"out": out, "cells": cells, "hashes": hashes, "problems": problems, "done": done,
            "notes": notes}


def _local_workers(workers: int | None) -> int:
    """Processes of a local cluster: one per core by default, and never more (each one beyond the
    cores only adds start-up time and memory; a thousand of them never finish starting)."""
    cores = os.cpu_count() or 1
    if workers is not None and workers > cores:
        warn_caller(f"workers={workers} is more than this machine's {cores} cores; using {cores} "
                    "(give --scheduler for a larger cluster)", UserWarning)
        return cores
    return workers or cores


@dataclass(frozen=True)
class _TaskError:
    """An occtoolbox error raised inside a Dask task, returned as a value: the driver raises it
    again as the same type and message, so the user reads one line, not a worker's "Compute
    Failed" log and remote traceback (and ResourceError, a MemoryError, which Dask cannot rebuild
    on the client, keeps its type)."""

    kind: str
    message: str
    attributes: tuple[tuple[str, object], ...]

    def error(self) -> OcctError:
        from occtoolbox import errors

        cls = getattr(errors, self.kind, OcctError)
        try:  # without calling __init__, whose arguments (ProblemFileError's) made the message
            exc = cls.__new__(cls)
            Exception.__init__(exc, self.message)
        except TypeError:  # MemoryError's __new__ (ResourceError) refuses that
            exc = cls(self.message)
        exc.__dict__.update(dict(self.attributes))
        return exc


def _guarded(function, *args):
    """``function(*args)`` inside a task, with an occtoolbox error (its own, or one an argument
    future already carries) returned as a :class:`_TaskError`."""
    for arg in args:
        if isinstance(arg, _TaskError):
            return arg
    try:
        return function(*args)
    except OcctError as exc:
        plain = tuple((k, v) for k, v in vars(exc).items()
                      if isinstance(v, str | int | float | type(None)))
        return _TaskError(type(exc).__name__, str(exc), plain)


def _unguarded(value):
    """A task's value, or its occtoolbox error raised here, in the driver."""
    if isinstance(value, _TaskError):
        raise value.error()
    return value


def _warm_up(client, spec: StudySpec, cell: Mapping, controller, threads: int) -> None:
    """A tiny cell on every worker first (8 runs, one draw): each loads the compiled kernels from
    numba's cache and receives the segment controller once, at start-up rather than in its first
    task. The time is the study's ``warm_up`` stage."""
    tiny = spec.with_sizes(runs=8, draws=1)
    futures = [client.submit(_guarded, _cell_rows, tiny, 0, cell, controller, threads, (0, 1),
                             workers=[worker], allow_other_workers=True, pure=False,
                             key=f"warm-up-{worker}")
               for worker in client.scheduler_info()["workers"]]
    for value in client.gather(futures):
        _unguarded(value)


def _cell_values(values: Mapping) -> str:
    return ", ".join(f"{k} = {v!r}" for k, v in values.items())


def _segments(spec: StudySpec, cells: Mapping[int, dict]) -> tuple[dict[int, str], dict]:
    """Each cell's segment hash, and each distinct segment problem by hash. A problem is built once
    per distinct set of ``parameters.*`` values (0.3 s each on the paper grid), not once per cell."""
    by_parameters: dict[tuple, object] = {}
    hashes = {}
    for i, cell in cells.items():
        key = tuple(sorted((k, v) for k, v in cell.items() if k.startswith("parameters.")))
        if key not in by_parameters:
            try:
                by_parameters[key] = cell_problem(spec, cell)
            except ProblemFileError as exc:  # the swept value is at fault, not the problem file
                raise ProblemFileError(spec.source, "axes." + ", axes.".join(k for k, _ in key),
                                       f"the cell {_cell_values(dict(key))} makes the segment "
                                       "problem invalid "
                                       f"({exc}); change those axis values") from None
        hashes[i] = by_parameters[key].hash
    return hashes, {problem.hash: problem for problem in by_parameters.values()}


def _check_controller_files(out: Path, notes: list[str]) -> None:
    """On resume, set aside every file in ``out/controllers`` that is no valid controller (damaged,
    truncated, or not one at all); a needed one is solved again."""
    from occtoolbox.errors import ControllerFileError
    from occtoolbox.solving.segment import SegmentController

    for path in sorted((out / "controllers").iterdir()):
        if path.name.startswith(".") and path.name.endswith(".part"):
            path.unlink()  # our own half-written controller of a killed run
            continue
        try:
            SegmentController.load(path)
        except ControllerFileError as exc:
            _set_aside(out, path, str(exc).removeprefix(f"{path}: ")[:160], notes)


def _controllers(spec: StudySpec, problems: Mapping, out: Path, client, notes: list[str],
                 swept: Mapping[str, Mapping] | None = None) -> dict:
    """One future per distinct segment (by hash), solved once per study and kept in ``out``.

    Each is a task, not scattered data, so that Dask can compute it again if the worker holding it
    dies; the file in ``out/controllers`` makes that, and a resumed study, a read instead of a solve.
    A file there solved for another problem than its name says is set aside and solved again.
    """
    from occtoolbox.errors import ControllerFileError
    from occtoolbox.solving.segment import SegmentController

    futures = {}
    for problem in problems.values():
        path = out / "controllers" / f"{problem.hash[:16]}.npz"
        if path.is_file():
            try:
                SegmentController.load(path, problem=problem)
            except ControllerFileError as exc:
                _set_aside(out, path, str(exc).removeprefix(f"{path}: ")[:160], notes)
        definition = json.loads(json.dumps(dict(problem.definition)))
        future = client.submit(_guarded, segment_controller, definition, str(spec.base.problem),
                               str(path.resolve()), key=f"segment-{problem.hash[:16]}")
        if not path.is_file():
            try:
                controller = _unguarded(future.result())
            except UnusableResultError as exc:
                values = (swept or {}).get(problem.hash)
                if not values:  # the base problem's own failure
                    raise
                # as an invalid swept value is (_segments): the axes are at fault, not the file
                raise ProblemFileError(spec.source, "axes." + ", axes.".join(values),
                                       f"the cell {_cell_values(values)} gives an unusable "
                                       f"controller ({exc}); change those axis values") from None
            controller.save(path, overwrite=True)  # the study's own folder
        futures[problem.hash] = future
    return futures


def _finish(spec: StudySpec, out: Path, seconds: float, stages: Mapping,
            notes: list[str]) -> StudyResult:
    import pyarrow as pa
    import pyarrow.parquet as pq

    # exactly the study's pieces: anything else in cells/ was set aside on resume, or is a stray
    # file the study did not write and does not read
    parts = [path for path in (_piece_file(out, piece) for piece in pieces(spec)) if path.is_file()]
    n_cells = len(spec.cells())
    tables = [pq.read_table(p) for p in parts]
    table = pa.concat_tables(tables, promote_options="default") if tables else pa.table({})
    if tables:
        fd, tmp = tempfile.mkstemp(prefix=".results.", suffix=".tmp", dir=out)
        os.close(fd)
        pq.write_table(table.sort_by([("cell", "ascending"), ("draw", "ascending"),
                                      ("mode", "descending")]), tmp)
        os.replace(tmp, out / "results.parquet")
    rows = table.to_pylist() if tables else []
    ratios = draw_ratios(rows)
    summary = {
        "name": spec.name, "source": spec.source, "cells": n_cells, "rows": len(rows),
        "complete": len(parts) == len(pieces(spec)),
        "seconds": round(seconds, 2),
        "stages": {k: round(v, 2) for k, v in stages.items()},
        "draws": spec.draws, "runs": spec.runs, "seed": spec.seed,
        "axes": {n: list(v) for n, v in spec.axes},
        "ratio": {"median": _q(ratios, 0.5), "q25": _q(ratios, 0.25), "q75": _q(ratios, 0.75)},
        "per_cell": _per_cell(spec, rows),
        "files": ["results.parquet", "summary.json", *FIGURES],
        "resume_notes": notes,
    }
    write_atomic(out / "summary.json", dumps(summary, indent=2).encode(), overwrite=True)
    if rows:
        draw_all(spec, rows, out)
    return StudyResult(out, summary)


def _q(values, q: float):
    return float(np.quantile(values, q)) if values else None


def _per_cell(spec: StudySpec, rows) -> list[dict]:
    out = []
    for i, cell in enumerate(spec.cells()):
        ratios = draw_ratios(rows, i)
        out.append({"cell": i, **cell, "draws_done": len(ratios), "median_ratio": _q(ratios, 0.5),
                    "q25": _q(ratios, 0.25), "q75": _q(ratios, 0.75)})
    return out
