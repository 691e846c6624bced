"""Intercept scenarios: the pursuer, the ground vehicles, switching settings and simulation options,
and their TOML files (``problems/five_vehicle_scenario.toml``). Errors name the file, the key and the fix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from occtoolbox.core.checks import boolean, choice, integer, probability, real, seed
from occtoolbox.definition.problem_file import check_keys, number, read_toml
from occtoolbox.errors import ArgumentError, ProblemFileError, ResourceError
from occtoolbox.solving.segment import LOOKUPS


@dataclass(frozen=True)
class Pose:
    """Planar position and heading (radians)."""

    x: float
    y: float
    heading: float

    def __post_init__(self) -> None:
        for name in ("x", "y", "heading"):
            object.__setattr__(self, name, real(f"pose {name}", getattr(self, name)))


#: Longest simulation accepted, in time steps (max_time / dt).
MAX_STEPS = 10_000_000
#: Fewest time steps a simulation may have: with none, no run that starts outside every target can
#: be captured, and a study or simulation would report nothing but timeouts.
MIN_STEPS = 1
#: Largest Monte Carlo accepted, in vehicle-steps (runs x vehicles x steps, an upper bound since
#: captured runs stop): about an hour on 2 cores. Split bigger studies into several seeds.
MAX_WORK = 1e11


@dataclass(frozen=True)
class SimulationOptions:
    """Time step, runs and lookup. Paper mode: ``dt=1``, explicit Euler, nearest lookup.

    ``lookup`` is how the segments' tables are read; ``None`` (the default) flies them as their U
    assumes, by each controller's own lookup (``SegmentController.lookup``: nearest for the paper's
    upwind files, linear for the accurate configuration), which must then be the same for all.

    ``steering_tau``, where given, makes every ground vehicle steer with a turn rate that is an
    Ornstein-Uhlenbeck process of that correlation time, whatever its segment problem models, with
    ``sigma_omega = sigma / steering_tau`` so that its long-run heading diffusion stays ``sigma``:
    a controller made for white steering can then be flown against correlated steering.
    """

    dt: float = 1.0
    runs: int = 1000
    seed: int = 0
    max_time: float = 5000.0
    lookup: str | None = None
    record_run: int | None = 0
    steering_tau: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "dt", real("dt", self.dt, positive=True))
        object.__setattr__(self, "runs", integer("runs", self.runs, minimum=1, maximum=10**9))
        object.__setattr__(self, "seed", seed("seed", self.seed))
        object.__setattr__(self, "max_time", real("max_time", self.max_time, positive=True))
        if self.lookup is not None:
            choice("lookup", self.lookup, LOOKUPS)
        if self.steering_tau is not None:
            object.__setattr__(self, "steering_tau", real("steering_tau", self.steering_tau,
                                                          positive=True))
        if self.record_run is not None:
            object.__setattr__(self, "record_run", integer("record_run", self.record_run, minimum=0))
        if self.steps < MIN_STEPS:
            raise ArgumentError(f"max_time / dt = {self.max_time:g} / {self.dt:g} gives "
                                f"{self.steps} steps, fewer than {MIN_STEPS}: no run could be "
                                "captured after the start; give a dt of at most max_time")
        if self.steps > MAX_STEPS:
            raise ResourceError(f"max_time / dt = {self.max_time:g} / {self.dt:g} = {self.steps:,} "
                                f"steps, more than the {MAX_STEPS:,} allowed; raise dt or lower "
                                "max_time")

    @property
    def steps(self) -> int:
        """Time steps after the start: ``floor(max_time / dt)``."""
        return int(math.floor(self.max_time / self.dt + 1e-9))


@dataclass(frozen=True, repr=False)
class Scenario:
    """A pursuer, N >= 1 ground vehicles, switching settings and simulation options.

    ``problem`` is the segment problem every vehicle uses unless ``vehicle_problems`` gives one
    problem file per vehicle (a mixed fleet).
    """

    problem: Path
    pursuer: Pose
    vehicles: tuple[Pose, ...]
    p: float = 0.05
    threshold: float | None = None
    switching: bool = True
    simulation: SimulationOptions = field(default_factory=SimulationOptions)
    source: str | None = None
    vehicle_problems: tuple[Path, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.pursuer, Pose) or not all(isinstance(v, Pose) for v in self.vehicles):
            raise ArgumentError("the pursuer and every vehicle must be Pose objects")
        object.__setattr__(self, "vehicles", tuple(self.vehicles))
        object.__setattr__(self, "vehicle_problems", tuple(Path(p) for p in self.vehicle_problems))
        if self.vehicle_problems and len(self.vehicle_problems) != len(self.vehicles):
            raise ArgumentError(f"vehicle_problems names {len(self.vehicle_problems)} problem "
                                f"files for {len(self.vehicles)} vehicles; give one per vehicle, "
                                "or none to share `problem`")
        object.__setattr__(self, "p", probability("switching p", self.p))
        if self.threshold is not None:
            object.__setattr__(self, "threshold", real("threshold", self.threshold, positive=True))
        boolean("switching", self.switching)
        if not isinstance(self.simulation, SimulationOptions):
            raise ArgumentError("simulation must be a SimulationOptions")

    def __repr__(self) -> str:
        files = sorted({p.name for p in self.problems})
        return (f"Scenario({len(self.vehicles)} vehicles, problem{'s' if len(files) > 1 else ''} "
                f"{', '.join(files)[:80]}, p={self.p:g}"
                + (f", threshold={self.threshold:g}" if self.threshold is not None else "")
                + f", {'switching' if self.switching else 'no switching'}, {self.simulation.runs} "
                f"runs at dt={self.simulation.dt:g})")

    @property
    def problems(self) -> tuple[Path, ...]:
        """The problem file of each vehicle."""
        return self.vehicle_problems or (Path(self.problem),) * len(self.vehicles)


SCENARIO_KEYS = {"problem", "description", "pursuer", "vehicle", "switching", "simulation"}
POSE_KEYS = {"x", "y", "heading_deg"}
VEHICLE_KEYS = POSE_KEYS | {"problem"}
SWITCHING_KEYS = {"p", "threshold", "enabled"}
SIMULATION_KEYS = {"dt", "runs", "seed", "max_time", "lookup", "steering_tau"}


def _pose(path, key, table, allowed=POSE_KEYS) -> Pose:
    if not isinstance(table, dict):
        raise ProblemFileError(path, key, "expected a table with x, y, heading_deg")
    check_keys(path, key, table, allowed)
    for k in POSE_KEYS:
        if k not in table:
            raise ProblemFileError(path, f"{key}.{k}", "missing; a pose needs x, y and heading_deg")
    return Pose(number(path, f"{key}.x", table["x"]), number(path, f"{key}.y", table["y"]),
                math.radians(number(path, f"{key}.heading_deg", table["heading_deg"])))


def load_scenario(path: str | Path) -> Scenario:
    """Parse a scenario file; errors name the key and the fix."""

    path = Path(path)
    data = read_toml(path)
    check_keys(path, "", data, SCENARIO_KEYS)
    if "pursuer" not in data:
        raise ProblemFileError(path, "pursuer", "missing [pursuer] table with x, y, heading_deg")
    pursuer = _pose(path, "pursuer", data["pursuer"])
    vehicles = data.get("vehicle")
    if not isinstance(vehicles, list) or not vehicles:
        raise ProblemFileError(path, "vehicle", "give at least one [[vehicle]] with x, y, heading_deg")
    poses = tuple(_pose(path, f"vehicle[{i}]", v, VEHICLE_KEYS) for i, v in enumerate(vehicles))
    shared = _problem_path(path, "problem", data["problem"]) if "problem" in data else None
    own = []
    for i, v in enumerate(vehicles):
        if "problem" in v:
            own.append(_problem_path(path, f"vehicle[{i}].problem", v["problem"]))
        elif shared is None:
            raise ProblemFileError(path, "problem", f"missing, and vehicle[{i}] names no problem "
                                   "of its own; give the segment problem file, relative to this "
                                   "scenario file")
        else:
            own.append(shared)
    problem = shared or own[0]
    vehicle_problems = tuple(own) if any(p != problem for p in own) else ()

    sw = data.get("switching", {})
    if not isinstance(sw, dict):
        raise ProblemFileError(path, "switching", "expected a table")
    check_keys(path, "switching", sw, SWITCHING_KEYS)
    p = number(path, "switching.p", sw.get("p", 0.05))
    if not 0 < p < 1:
        raise ProblemFileError(path, "switching.p", f"must lie in (0, 1), got {p}")
    threshold = sw.get("threshold")
    if threshold is not None:
        threshold = number(path, "switching.threshold", threshold, positive=True)
    enabled = sw.get("enabled", True)
    if not isinstance(enabled, bool):
        raise ProblemFileError(path, "switching.enabled", "must be true or false")

    sim = data.get("simulation", {})
    if not isinstance(sim, dict):
        raise ProblemFileError(path, "simulation", "expected a table")
    check_keys(path, "simulation", sim, SIMULATION_KEYS)
    kwargs = {}
    for key in ("dt", "max_time", "steering_tau"):
        if key in sim:
            kwargs[key] = number(path, f"simulation.{key}", sim[key], positive=True)
    for key in ("runs", "seed"):
        if key in sim:
            v = sim[key]
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if key == "runs" else 0):
                raise ProblemFileError(path, f"simulation.{key}", "must be a "
                                       f"{'positive' if key == 'runs' else 'non-negative'} integer")
            kwargs[key] = v
    if "lookup" in sim:
        if sim["lookup"] not in LOOKUPS:
            raise ProblemFileError(path, "simulation.lookup", f"must be one of {list(LOOKUPS)}")
        kwargs["lookup"] = sim["lookup"]
    return Scenario(problem, pursuer, poses, p, threshold, enabled, SimulationOptions(**kwargs),
                    str(path), vehicle_problems)


def _problem_path(path: Path, key: str, value) -> Path:
    """A problem file named in a scenario, relative to the scenario file."""
    if not isinstance(value, str) or not value:
        raise ProblemFileError(path, key, "expected the problem file's path, relative to this "
                               "scenario file")
    problem = (path.parent / value).resolve()
    if not problem.is_file():
        raise ProblemFileError(path, key, f"{problem} does not exist; fix the relative path")
    return problem
