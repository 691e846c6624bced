"""Monte Carlo of the multi-vehicle intercept: a Dubins pursuer switching among segment controllers.

The pursuer follows eqs. (1)-(3) with the active controller's heading rate; each ground vehicle
follows (4)-(6) with a random-walk heading, or, for a 5-D segment (axis ``omega``) or with
``SimulationOptions.steering_tau``, with a turn rate that is an Ornstein-Uhlenbeck process.
Relative coordinates are (19)-(21). Runs are vectorised and seeded. Parameters ``v_A``, ``v_G`` and
``sigma`` (and ``tau``, ``sigma_omega`` for correlated steering) come from the segment problem's
parameters.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from occtoolbox.core.checks import require_memory
from occtoolbox.core.progress import Progress
from occtoolbox.definition.problem import SegmentProblem
from occtoolbox.definition.sets import BOUNDARY_TOLERANCE
from occtoolbox.errors import AccuracyWarning, ArgumentError, ResourceError, warn_caller
from occtoolbox.solving.segment import SegmentController
from occtoolbox.supervision.supervisor import BAD_TIMES_MESSAGE, SwitchingSupervisor, SwitchLog

from .kernels import BAD_TIMES, DONE, advance, observe, run_steps
from .scenario import MAX_WORK, Scenario, SimulationOptions

REQUIRED_PARAMETERS = ("v_A", "v_G", "sigma")
#: The axes a segment may have, in order: the paper's, then the pursuer's speed, then the
#: vehicle's turn rate (correlated steering).
AXES = ("r", "phi", "alpha", "v", "omega")
#: Parameters a segment with a turn-rate axis needs: the turn rate's correlation time and noise.
CORRELATED_PARAMETERS = ("tau", "sigma_omega")


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Map angles to [-pi, pi)."""
    return np.mod(np.asarray(a) + np.pi, 2 * np.pi) - np.pi


def relative_state(px, py, ptheta, gx, gy, gtheta) -> np.ndarray:
    """Eqs. (19)-(21): ``(r, phi, alpha)`` of each vehicle relative to the pursuer.

    Pursuer arrays have shape ``(runs,)``, vehicle arrays ``(runs, N)``; the result ``(3, runs, N)``.
    """
    dx = gx - px[:, None]
    dy = gy - py[:, None]
    r = np.hypot(dx, dy)
    phi = wrap_angle(np.arctan2(dy, dx) - ptheta[:, None])
    alpha = wrap_angle(gtheta - ptheta[:, None])
    return np.stack([r, phi, alpha])


@dataclass(repr=False)
class SimulationResult:
    """Capture times (NaN where not captured by ``max_time``), switch counts and the switch log."""

    capture_time: np.ndarray
    switches: np.ndarray
    log: SwitchLog
    captured_by: np.ndarray
    max_time: float
    record: dict | None = None
    #: The lookup the segments were flown by (:func:`flown_lookup`).
    lookup: str = "nearest"

    def __repr__(self) -> str:
        mean, (lo, hi) = self.mean_time()
        return (f"SimulationResult({self.capture_time.size:,} runs: mean time {mean:.2f} "
                f"[{lo:.2f}, {hi:.2f}] over captured runs, {self.uncaptured} uncaptured by "
                f"t = {self.max_time:g}, switches 0-{int(self.switches.max()) if self.switches.size else 0})")

    @property
    def captured(self) -> np.ndarray:
        return np.isfinite(self.capture_time)

    @property
    def uncaptured(self) -> int:
        return int((~self.captured).sum())

    def mean_time(self) -> tuple[float, tuple[float, float]]:
        """Mean capture time over captured runs and its normal 95% CI."""
        t = self.capture_time[self.captured]
        if t.size == 0:
            return math.nan, (math.nan, math.nan)
        mean = float(t.mean())
        half = 1.96 * float(t.std(ddof=1)) / math.sqrt(t.size) if t.size > 1 else math.inf
        return mean, (mean - half, mean + half)

    def switch_histogram(self) -> np.ndarray:
        return np.bincount(self.switches[self.captured] if self.captured.any() else
                           np.zeros(0, dtype=np.int64), minlength=1)

    def summary(self) -> dict:
        mean, ci = self.mean_time()
        hist = self.switch_histogram()
        return {
            "runs": int(self.capture_time.size),
            "mean_time": mean,
            "ci95": [ci[0], ci[1]],
            "switch_histogram": hist.tolist(),
            "max_switches": int(self.switches.max()) if self.switches.size else 0,
            "uncaptured": self.uncaptured,
            "lookup": self.lookup,
        }


def histogram_ci(counts: np.ndarray, n: int, z: float = 1.96) -> tuple[np.ndarray, np.ndarray]:
    """Wilson 95% intervals for the normalised frequencies ``counts / n``."""
    p = counts / n
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * np.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    return centre - half, centre + half


@dataclass(frozen=True)
class Fleet:
    """Per-vehicle physics and lookup tables for the numba kernels, one row per vehicle.

    Vehicles sharing a controller share its tables; each distinct controller's expected times and
    control values are stored once, end to end, in ``U``, ``turn`` and ``accel``.

    With 4-D speed segments (axes r, phi, alpha, v) the pursuer's speed is a state: it starts at
    ``v_a`` and follows the acceleration ``a`` within the v axis, ``[speed_lo, speed_hi]``. With 3-D
    segments it stays ``v_a`` (``accel`` is zero, the bounds infinite).

    A vehicle whose segment has a turn-rate axis (``omega``, 5-D) steers with that turn rate, an
    Ornstein-Uhlenbeck process of correlation time ``tau`` and noise ``sigma_omega``; the others
    steer by white noise of ``sigma`` (``tau`` infinite).
    """

    v_a: float
    v_g: np.ndarray
    sigma: np.ndarray
    tables: tuple
    speed_lo: float = -math.inf
    speed_hi: float = math.inf
    tau: np.ndarray | None = None
    sigma_omega: np.ndarray | None = None

    def steering(self, dt: float, steering_tau: float | None = None) -> np.ndarray:
        """Per vehicle ``(sigma sqrt(dt), dt / tau, sigma_omega sqrt(dt))`` for the kernels' Euler
        step: white steering has only the first, correlated steering only the others. With
        ``steering_tau`` every vehicle steers correlated with that time and ``sigma_omega = sigma /
        steering_tau``, which keeps each vehicle's long-run heading diffusion."""
        tau, sigma_omega = self.correlation(steering_tau)
        correlated = np.isfinite(tau)
        root = math.sqrt(dt)
        return np.ascontiguousarray(np.stack([
            np.where(correlated, 0.0, self.sigma * root),
            np.where(correlated, dt / np.where(correlated, tau, 1.0), 0.0),
            np.where(correlated, sigma_omega * root, 0.0)], axis=1))

    def correlation(self, steering_tau: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Each vehicle's turn-rate correlation time (``inf``: white steering) and noise."""
        if steering_tau is not None:
            tau = np.full(self.v_g.shape, float(steering_tau))
            return tau, self.sigma / tau
        none = np.full(self.v_g.shape, math.inf)
        return (none if self.tau is None else self.tau,
                np.zeros(self.v_g.shape) if self.sigma_omega is None else self.sigma_omega)

    def initial_turn_rates(self, runs: int, seed: int, steering_tau: float | None = None):
        """Turn rates at the start, ``(runs, N)``: drawn from each correlated vehicle's stationary
        law ``N(0, sigma_omega^2 tau / 2)`` (0 for white steering), from a stream of their own, so
        that the heading noise is the same draws as with white steering."""
        tau, sigma_omega = self.correlation(steering_tau)
        std = np.where(np.isfinite(tau), sigma_omega * np.sqrt(np.where(np.isfinite(tau), tau, 0.0)
                                                                / 2.0), 0.0)
        if not std.any():
            return np.zeros((runs, std.size))
        return np.random.default_rng([seed, 1]).standard_normal((runs, std.size)) * std

    @classmethod
    def from_controllers(cls, controllers: Sequence[SegmentController]) -> Fleet:
        check_fleet([c.problem for c in controllers])
        unique = list({id(c): c for c in controllers}.values())  # in order of first use
        index = {id(c): i for i, c in enumerate(unique)}
        sizes = np.array([c.grid.size for c in unique], dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
        which = np.array([index[id(c)] for c in controllers])
        rows = [_grid_rows(c) for c in controllers]
        per_vehicle = [np.ascontiguousarray(np.stack(col)) for col in zip(*rows, strict=True)]
        U = np.concatenate([np.asarray(c.time_grid, dtype=float).ravel() for c in unique])
        turn = np.concatenate([_control_table(c, 0) for c in unique])
        accel = np.concatenate([_control_table(c, 1) for c in unique])
        params = [c.problem.sde.params for c in controllers]
        speed = controllers[0].grid.axes[3] if controllers[0].grid.ndim >= 4 else None
        correlated = controllers[0].grid.ndim == 5
        return cls(v_a=float(params[0]["v_A"]),
                   v_g=np.array([float(p["v_G"]) for p in params]),
                   sigma=np.array([float(p["sigma"]) for p in params]),
                   tables=(starts[which], sizes[which], *per_vehicle[:4], U, turn, accel,
                           *per_vehicle[4:]),
                   speed_lo=-math.inf if speed is None else speed.lo,
                   speed_hi=math.inf if speed is None else speed.hi,
                   tau=np.array([float(p["tau"]) if correlated else math.inf for p in params]),
                   sigma_omega=np.array([float(p["sigma_omega"]) if correlated else 0.0
                                         for p in params]))


def _control_table(controller: SegmentController, column: int) -> np.ndarray:
    """The policy's value of one control component per grid state, flat: 0 is the turn rate, 1 the
    acceleration of a 4-D speed segment (zeros for a 3-D segment: its pursuer keeps its speed)."""
    if column == 1 and controller.grid.ndim == 3:
        return np.zeros(controller.grid.size)
    values = controller.controls.values[:, column]
    return np.ascontiguousarray(values[np.asarray(controller.policy_grid).ravel()], dtype=float)


def _grid_rows(controller: SegmentController) -> tuple:
    """One vehicle's rows of the kernel arrays: its grid, its target box, and where its controls are
    read off the box's faces (``SegmentProblem.face_band``)."""
    grid = controller.grid
    axes = grid.axes
    t_lo = np.full(grid.ndim, -np.inf)
    t_hi = np.full(grid.ndim, np.inf)
    for name, a, b in controller.problem.target.bounds:
        d = grid.index(name)
        t_lo[d], t_hi[d] = a, b
    lo, step, n, periodic = grid.lookup_arrays()
    return (lo, step, n, periodic, t_lo, t_hi,
            np.array([a.hi - a.lo if a.periodic else np.inf for a in axes]),
            BOUNDARY_TOLERANCE * step, controller.problem.face_band)


def _label(problem) -> str:
    return problem.source or f"problem '{problem.name}'"


def check_fleet(problems: Sequence) -> None:
    """Refuse segment problems that cannot be combined in one intercept.

    Every problem needs the intercept's axes and parameters; all must share what the pursuer
    brings to each of them, its speed ``v_A`` and its control set. Errors name both files.
    """
    for problem in problems:
        if problem is None:
            raise ArgumentError("a controller carries no problem definition (target, parameters); "
                                "solve it from a problem file")
        missing = [k for k in REQUIRED_PARAMETERS if k not in problem.sde.params]
        if missing:
            raise ArgumentError(f"{_label(problem)}: the intercept simulator needs parameters "
                                f"{list(REQUIRED_PARAMETERS)} in the problem's [parameters]; "
                                f"missing {missing}")
        if problem.grid.names not in (AXES[:3], AXES[:4], AXES):
            raise ArgumentError(f"{_label(problem)}: the intercept simulator needs axes (r, phi, "
                                f"alpha), or (r, phi, alpha, v) with the pursuer's speed v, or "
                                f"(r, phi, alpha, v, omega) with the vehicle's turn rate omega as "
                                f"well, in that order; got {problem.grid.names}")
        missing = [k for k in CORRELATED_PARAMETERS if k not in problem.sde.params]
        if problem.grid.ndim == 5 and missing:
            raise ArgumentError(f"{_label(problem)}: a segment with the turn-rate axis omega needs "
                                f"its Ornstein-Uhlenbeck parameters {list(CORRELATED_PARAMETERS)} "
                                f"in [parameters]; missing {missing}")
        if problem.grid.ndim >= 4 and problem.controls.values.shape[1] != 2:
            raise ArgumentError(f"{_label(problem)}: a speed segment (axis v) needs two controls, "
                                f"the turn rate and then the acceleration; got "
                                f"{list(problem.controls.names)}")
        if problem.target is None:
            raise ArgumentError(f"{_label(problem)}: the intercept needs a [target]")
    first = problems[0]
    if first.grid.ndim >= 4:
        speed = first.grid.axes[3]
        if not speed.lo <= float(first.sde.params["v_A"]) <= speed.hi:
            raise ArgumentError(f"{_label(first)}: the pursuer's initial speed v_A = "
                                f"{first.sde.params['v_A']:g} lies outside its speed axis v "
                                f"[{speed.lo:g}, {speed.hi:g}]; set [parameters] v_A inside it")
    for other in problems[1:]:
        if other.grid.ndim != first.grid.ndim or (
                first.grid.ndim >= 4 and (other.grid.axes[3].lo, other.grid.axes[3].hi) !=
                (first.grid.axes[3].lo, first.grid.axes[3].hi)):
            raise ArgumentError(
                f"{_label(first)} and {_label(other)} differ in their axes: one has a speed axis v "
                "and the other not, or a turn-rate axis omega, or their speed ranges differ; one "
                "pursuer pursues every vehicle, so give all problems the same axes")
        if float(other.sde.params["v_A"]) != float(first.sde.params["v_A"]):
            raise ArgumentError(
                f"the pursuer's speed differs between {_label(first)} (v_A = "
                f"{first.sde.params['v_A']:g}) and {_label(other)} (v_A = "
                f"{other.sde.params['v_A']:g}); one pursuer pursues every vehicle, so give all "
                "problems the same [parameters] v_A")
        a, b = first.controls, other.controls
        if a.names != b.names or a.values.shape != b.values.shape or \
                not np.array_equal(a.values, b.values):
            raise ArgumentError(
                f"the pursuer's control set differs between {_label(first)} ({list(a.names)}, "
                f"{a.size} values) and {_label(other)} ({list(b.names)}, {b.size} values); one "
                "pursuer turns the same way in every segment, so give all problems the same "
                "[[control]] tables")


def load_fleet(scenario: Scenario, progress: bool = False) -> tuple[list[SegmentController], list]:
    """The controller of each vehicle of ``scenario``, each distinct problem solved once or read
    from the cache (keyed by the problem's hash).

    The problems are checked to combine (:func:`check_fleet`) before anything is solved.

    Returns
    -------
    controllers : list of SegmentController
        One per vehicle; vehicles with the same problem share one object.
    solved : list of dict
        Per distinct problem: ``problem`` (file), ``cache`` (file) and ``hit`` (from the cache).
    """
    from occtoolbox.definition.problem_file import load_problem
    from occtoolbox.solving.cache import cached_controller

    by_path: dict[Path, SegmentProblem] = {}
    for path in scenario.problems:
        if path not in by_path:
            by_path[path] = load_problem(path)
    check_fleet(list(by_path.values()))
    by_hash: dict[str, SegmentController] = {}
    solved = []
    for path, problem in by_path.items():
        if problem.hash not in by_hash:
            controller, hit, cache = cached_controller(problem, progress=progress)
            by_hash[problem.hash] = controller
            solved.append({"problem": str(path), "cache": str(cache), "hit": hit})
    return [by_hash[by_path[p].hash] for p in scenario.problems], solved


def check_size(runs: int, n_vehicles: int, steps: int) -> None:
    """Refuse a Monte Carlo too long or too large for this machine, before it starts: a study
    checks every cell with this in its driver, before any task is sent."""
    work = float(runs) * n_vehicles * (steps + 1)
    if work > MAX_WORK:
        raise ResourceError(
            f"{runs:,} runs x {n_vehicles} vehicles x {steps + 1:,} steps = {work:.3g} vehicle-steps, "
            f"more than the {MAX_WORK:.0e} allowed (about an hour); use fewer runs (several seeds), "
            "a larger dt or a smaller max_time")
    # positions, headings, lookups, noise and masks: about 8 arrays per (run, vehicle), 12 per run
    require_memory(f"a Monte Carlo of {runs:,} runs x {n_vehicles} vehicles",
                   8.0 * runs * (8 * n_vehicles + 12), "use fewer runs and combine several seeds")


def flown_lookup(controllers: Sequence[SegmentController], options: SimulationOptions) -> str:
    """The lookup the simulation flies: ``options.lookup``, or with ``None`` the controllers' own.

    Where a segment's U is for another lookup than the one flown, the supervisor compares times that
    are not the flown ones (about 1% apart on the accurate intercept, docs/validation.md, "The
    lookup U is computed for"): a lookup set by hand is then warned of, and ``None`` over
    controllers of both lookups is refused, since the kernels fly one lookup for every vehicle.
    """
    own = sorted({c.lookup for c in controllers})
    if options.lookup is None:
        if len(own) > 1:
            raise ArgumentError(
                f"the segments' U are expected times flown by {' and '.join(own)} lookup, and a "
                "simulation flies every segment by one lookup; set [simulation] lookup in the "
                "scenario (SimulationOptions.lookup) to the one to fly, or solve the segments with "
                "the same [solver] lookup")
        return own[0]
    other = [name for name in own if name != options.lookup]
    if other:
        warn_caller(f"the simulation flies the segments by {options.lookup} lookup, but their U is "
                    f"the expected time flown by {' and '.join(other)} lookup; set [simulation] "
                    f"lookup = {other[0]!r} in the scenario (SimulationOptions.lookup), or leave "
                    "it out, to fly them as their U assumes", AccuracyWarning)
    return options.lookup


def simulate(controllers: SegmentController | Sequence[SegmentController], scenario: Scenario,
             options: SimulationOptions | None = None, supervisor: SwitchingSupervisor | None = None,
             progress: bool = False) -> SimulationResult:
    """Monte Carlo of the multi-vehicle intercept.

    Parameters
    ----------
    controllers : SegmentController or sequence of them
        One per vehicle; a single controller is shared by all (as in the paper).
    scenario : Scenario
    options : SimulationOptions, optional
        Defaults to ``scenario.simulation``.
    supervisor : SwitchingSupervisor, optional
        Defaults to one built from the scenario's ``p``, ``threshold`` and ``switching``.
    """
    options = options or scenario.simulation
    n_vehicles = len(scenario.vehicles)
    if n_vehicles < 1:
        raise ArgumentError("a scenario needs at least one ground vehicle")
    if isinstance(controllers, SegmentController):
        controllers = [controllers] * n_vehicles
    if len(controllers) != n_vehicles:
        raise ArgumentError(f"got {len(controllers)} controllers for {n_vehicles} vehicles")
    fleet = Fleet.from_controllers(controllers)
    _check_steering(fleet, options)
    options = replace(options, lookup=flown_lookup(controllers, options))
    supervisor = supervisor or SwitchingSupervisor(scenario.p, scenario.threshold, scenario.switching)

    runs, steps = options.runs, options.steps
    check_size(runs, n_vehicles, steps)
    rng = np.random.default_rng(options.seed)
    rec = options.record_run
    if rec is not None and not 0 <= rec < runs:
        raise ArgumentError(f"record_run must be in [0, {runs}), got {rec}")
    state = _State(
        px=np.full(runs, scenario.pursuer.x), py=np.full(runs, scenario.pursuer.y),
        pth=np.full(runs, scenario.pursuer.heading),
        gx=np.tile([v.x for v in scenario.vehicles], (runs, 1)).astype(float),
        gy=np.tile([v.y for v in scenario.vehicles], (runs, 1)).astype(float),
        gth=np.tile([v.heading for v in scenario.vehicles], (runs, 1)).astype(float),
        gw=fleet.initial_turn_rates(runs, options.seed, options.steering_tau),
        pv=np.full(runs, fleet.v_a),
        capture=np.full(runs, np.nan), captured_by=np.full(runs, -1),
        running=np.ones(runs, dtype=bool))
    bar = Progress("simulate", progress, quantity="runs left")
    # the library's own supervisor runs compiled; any other object is driven step by step
    drive = _run_compiled if type(supervisor) is SwitchingSupervisor else _run_python
    record = drive(state, fleet, supervisor, options, rng, rec, bar)
    switches = supervisor.log.counts(runs)
    capture, captured_by = state.capture, state.captured_by
    return SimulationResult(capture, switches, supervisor.log, captured_by, options.max_time, record,
                            options.lookup)


def _check_steering(fleet: Fleet, options: SimulationOptions) -> None:
    """Refuse a time step the Euler step of a correlated turn rate cannot follow: ``dt < tau``."""
    tau = fleet.correlation(options.steering_tau)[0]
    if np.isfinite(tau).any() and options.dt >= float(tau.min()):
        where = ("[simulation] steering_tau" if options.steering_tau is not None else
                 "the segment's [parameters] tau")
        raise ArgumentError(f"{where} = {float(tau.min()):g} is not above the simulation's dt = "
                            f"{options.dt:g}: the Euler step of the vehicles' turn rate needs dt < "
                            "tau (and a few steps per tau to be accurate); lower [simulation] dt")


@dataclass
class _State:
    """Positions and headings of every run, and which runs are still running."""

    px: np.ndarray
    py: np.ndarray
    pth: np.ndarray
    gx: np.ndarray
    gy: np.ndarray
    gth: np.ndarray
    gw: np.ndarray
    pv: np.ndarray
    capture: np.ndarray
    captured_by: np.ndarray
    running: np.ndarray

    @property
    def poses(self) -> tuple:
        """Pursuer position, heading and speed, then the vehicles' positions, headings and turn
        rates."""
        return self.px, self.py, self.pth, self.pv, self.gx, self.gy, self.gth, self.gw


#: Steps per compiled call: the progress bar and Ctrl-C are served between calls.
_CHUNK = 256
#: Rows of the switch buffer per run: a chunk rarely holds more switches than this.
_EVENT_ROWS = 4


def _run_compiled(state: _State, fleet: Fleet, supervisor: SwitchingSupervisor,
                  options: SimulationOptions, rng, rec: int | None, bar: Progress) -> dict | None:
    """The whole loop in :func:`~occtoolbox.intercept.kernels.run_steps`, a chunk of steps a call.

    Gives the numbers of :func:`_run_python` bit for bit (same noise, same order of operations),
    leaves ``supervisor`` as that loop would, and is several times faster: no Python per step.
    """
    runs, n_vehicles = state.gx.shape
    steps, dt = options.steps, options.dt
    active = np.zeros(runs, dtype=np.int64)
    reference = np.zeros(runs)
    times = np.zeros((runs, n_vehicles))
    turns = np.zeros((runs, n_vehicles))
    accels = np.zeros((runs, n_vehicles))
    noise = np.empty((runs, n_vehicles))
    capacity = _EVENT_ROWS * runs  # a call returns early rather than overflow it
    events = np.empty((capacity, 3), dtype=np.int64)
    event_U = np.empty((capacity, 4))
    record_rows = np.empty((_CHUNK, 5 + 2 * n_vehicles))
    record_U = np.empty((_CHUNK, n_vehicles))
    threshold = -math.inf if supervisor.threshold is None else supervisor.threshold
    steering = fleet.steering(dt, options.steering_tau)
    kept, kept_U = [], []
    k = 0
    started = False
    while True:
        # step 0 alone: the log starts from the supervisor's first choice
        stop = 1 if k == 0 else min(k + _CHUNK, steps + 1)
        k, status, n_events, n_record = run_steps(
            k, stop, steps, dt, *state.poses, *fleet.tables, options.lookup == "linear",
            fleet.speed_lo, fleet.speed_hi, fleet.v_g, steering, rng,
            supervisor.p, threshold, supervisor.enabled, state.running, state.capture,
            state.captured_by, active, reference, times, turns, accels, noise, events, event_U,
            -1 if rec is None else rec, record_rows, record_U)
        if status == BAD_TIMES:
            raise ArgumentError(BAD_TIMES_MESSAGE)
        if not started:
            started = True
            supervisor.n_controllers = n_vehicles
            supervisor.active, supervisor.reference = active, reference
            supervisor.log = SwitchLog(supervisor.p, active.copy(), reference.copy())
        if n_events:
            e, eU = events[:n_events], event_U[:n_events]
            supervisor.log.extend(eU[:, 0], e[:, 0], e[:, 1], e[:, 2], eU[:, 1], eU[:, 2], eU[:, 3])
        if n_record:
            kept.append(record_rows[:n_record].copy())
            kept_U.append(record_U[:n_record].copy())
        left = float(state.running.sum())
        if status == DONE:
            bar.close(k - 1, left)
            break
        bar.update(k - 1, left)
    if rec is None:
        return None
    rows = np.concatenate(kept)
    return {"t": rows[:, 0], "pursuer": rows[:, 1:4], "vehicles": rows[:, 5:].reshape(-1, n_vehicles, 2),
            "active": rows[:, 4].astype(np.int64), "U": np.concatenate(kept_U),
            "switches": supervisor.log.events(rec)}


def _run_python(state: _State, fleet: Fleet, supervisor, options: SimulationOptions, rng,
                rec: int | None, bar: Progress) -> dict | None:
    """The loop in Python, one compiled observation and move a step: any supervisor object with
    ``start``, ``update``, ``active`` and ``log`` (the reference form of :func:`_run_compiled`)."""
    runs, n_vehicles = state.gx.shape
    steps, dt = options.steps, options.dt
    px, py, pth, pv, gx, gy, gth, gw = state.poses
    steering = fleet.steering(dt, options.steering_tau)
    running, capture, captured_by = state.running, state.capture, state.captured_by
    record = None if rec is None else {"t": [], "pursuer": [], "vehicles": [], "active": [], "U": []}
    rows = np.arange(runs)
    times_all = np.zeros((runs, n_vehicles))
    ctrl_all = np.zeros((runs, n_vehicles))
    accel_all = np.zeros((runs, n_vehicles))
    inside = np.zeros((runs, n_vehicles), dtype=bool)
    linear = options.lookup == "linear"
    for k in range(steps + 1):
        t = k * dt
        observe(px, py, pth, pv, gx, gy, gth, gw, *fleet.tables, linear, running, times_all, ctrl_all,
                accel_all, inside)
        new = running & inside.any(axis=1)
        capture[new] = t
        captured_by[new] = np.argmax(inside[new], axis=1)
        running &= ~new
        if k == 0:
            supervisor.start(times_all)
        else:
            supervisor.update(t, times_all, running)
        active = supervisor.active
        if record is not None and (running[rec] or new[rec]):
            record["t"].append(t)
            record["pursuer"].append((px[rec], py[rec], pth[rec]))
            record["vehicles"].append(np.stack([gx[rec], gy[rec]], axis=1).copy())
            record["active"].append(int(active[rec]))
            record["U"].append(times_all[rec].copy())
        if not running.any() or k == steps:
            break
        noise = rng.standard_normal((runs, n_vehicles))
        advance(px, py, pth, pv, gx, gy, gth, gw, ctrl_all[rows, active],
                accel_all[rows, active], noise, running, fleet.speed_lo, fleet.speed_hi, fleet.v_g,
                steering, dt)
        bar.update(k, float(running.sum()))
    bar.close(k, float(running.sum()))
    if record is None:
        return None
    record = {key: np.asarray(val) for key, val in record.items()}
    record["switches"] = supervisor.log.events(rec)
    return record
