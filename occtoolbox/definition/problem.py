"""The segment problem: grid, SDE, controls, target, avoid set and costs, tied together."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from types import MappingProxyType

import numpy as np

from occtoolbox.core._html import html_table
from occtoolbox.core.checks import choice, format_bytes, format_count, integer, real, require_memory
from occtoolbox.core.table_kernels import off_faces_all
from occtoolbox.definition.dynamics import SDE, ControlSet
from occtoolbox.definition.expressions import Expression
from occtoolbox.definition.grid import Grid, check_name
from occtoolbox.definition.scheme import Scheme
from occtoolbox.definition.sets import Box, Region, face_band, face_sources, union_contains
from occtoolbox.errors import ArgumentError

#: Generator name -> coefficient of sigma^2 in its second-order term: Itos b.grad + 1/2 sigma^2 d2,
#: or the literal sigma^2 d2 of the papers eq. (24).
DIFFUSION_FACTORS = {"ito": 0.5, "paper": 1.0}
GENERATORS = tuple(DIFFUSION_FACTORS)
#: ``SolverSettings.bk_margin`` value that derives the margins from the policy (occtoolbox.chains.edges).
AUTO_MARGIN = "auto"
#: How a controller's table is read when it is flown (``SolverSettings.lookup``).
LOOKUPS = ("nearest", "linear")
#: States per chunk where masks are computed without holding every coordinate.
MASK_CHUNK = 1 << 20


#: Bytes per state of a solve on the on-the-fly chain, whatever the controls: V, U, the policy and
#: the residual's work arrays (float64 and int64 each), the status and masks, and the saved tables.
#: Measured: docs/performance.md ("On-the-fly transitions").
ON_THE_FLY_BYTES = 64


def solve_bytes(n_states: int, ndim: int, n_controls: int, storage: str = "stored") -> int:
    """Estimated peak memory of building the chain and solving the HJB and Kolmogorov equations.

    With ``storage = "on-the-fly"`` nothing is stored per control: :data:`ON_THE_FLY_BYTES` a state.

    The chain stores ``(2 ndim + 2)`` float64 per state and control (probabilities, holding time,
    cost); the neighbour table, the policy system and its multigrid copies about four tables of
    ``2 ndim`` entries per state; the Krylov basis 31 vectors and the solvers' work arrays about a
    dozen more; the build evaluates drift and diffusion (``2 ndim`` values) per state several times.
    On the paper grid (518,400 states, 3 controls) this gives 0.45 GB against a measured peak of
    0.53-0.57 GB with the interpreter and libraries.
    """
    if storage == "on-the-fly":
        return int(n_states) * ON_THE_FLY_BYTES
    per_state = n_controls * (2 * ndim + 2) * 8 + 4 * 2 * ndim * 8 + 43 * 8 + 6 * ndim * 8
    return int(n_states) * per_state


def check_resources(grid: Grid, n_controls: int, storage: str = "stored") -> None:
    """Refuse, before any allocation, a problem whose solve would not fit in memory."""
    needed = solve_bytes(grid.size, grid.ndim, n_controls, storage)
    chain = ("transitions on the fly" if storage == "on-the-fly" else
             f"chain {format_bytes(grid.size * n_controls * (2 * grid.ndim + 2) * 8)}")
    require_memory(
        f"a grid of {format_count(grid.size)} states x {n_controls:,} controls ({chain})", needed,
        "use fewer grid points (n or a larger step) or fewer control values"
        + ("" if storage == "on-the-fly" else ", or [scheme] storage = \"on-the-fly\""))


@dataclass(frozen=True)
class Costs:
    """Running cost ``c(x, u)`` (1 = minimum time), penalty ``M`` on the avoid set, discount rate.

    ``running`` is a number, an :class:`~occtoolbox.definition.expressions.Expression`, or a
    vectorised callable ``c(x, u, params) -> (n,)``. The terminal cost is 0 on the target.
    """

    running: float | Expression | Callable = 1.0
    penalty: float = 1000.0
    discount: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "penalty", real("penalty M", self.penalty, nonnegative=True))
        object.__setattr__(self, "discount", real("discount rate", self.discount, nonnegative=True))
        if not (isinstance(self.running, Expression) or callable(self.running)):
            object.__setattr__(self, "running", real("running cost", self.running, nonnegative=True))

    def running_values(self, sde: SDE, names, controls, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        n = x.shape[1]
        if isinstance(self.running, (int, float)):
            return np.full(n, float(self.running))
        if isinstance(self.running, Expression):
            env = dict(sde.params)
            env.update(zip(names, x, strict=True))
            env.update(zip(controls, np.atleast_1d(u), strict=True))
            return np.broadcast_to(np.asarray(self.running.evaluate(env), float), (n,)).copy()
        return np.broadcast_to(np.asarray(self.running(x, u, sde.params), float), (n,)).copy()

    def describe(self) -> dict:
        running = self.running
        if isinstance(running, Expression):
            running = running.source
        elif callable(running):
            running = f"{getattr(running, '__module__', '?')}.{getattr(running, '__qualname__', '?')}"
        return {"running": running, "penalty": self.penalty, "discount": self.discount}


def _check_names(axes: tuple[str, ...], controls: tuple[str, ...], params: tuple[str, ...]) -> None:
    """Axis, control and parameter names must be distinct and shadow nothing in the language."""
    seen: dict[str, str] = {}
    for kind, names in (("axis", axes), ("control", controls), ("parameter", params)):
        for name in names:
            check_name(name, kind)
            if name in seen:
                raise ArgumentError(f"{kind} name '{name}' is also a {seen[name]} name; every axis, "
                                    "control and parameter needs its own name")
            seen[name] = kind


@dataclass(frozen=True)
class SolverSettings:
    """Default solver choices and stopping rules stored with a problem (overridable per call).

    ``tol`` bounds the error of V for the HJB (see docs/method.md), ``bk_tol`` the relative
    residual of the Kolmogorov system.

    ``bk_margin`` holds ``(axis, below, above)`` triples, in internal units: U is computed on the
    grid extended by that much beyond the bounded axis' edges, where the controller flies on with
    its edge entries (nearest lookup clips), as it does in closed loop. Without a margin the chain
    reflects there, which makes U too short near an edge that the flown paths cross (docs/method.md,
    "Open edges"). ``bk_margin = "auto"`` derives them from the policy after the HJB
    (:func:`occtoolbox.chains.edges.derive_margins`): the accurate configuration of a problem file uses it.

    ``lookup`` is how the controller is flown, the feedback law whose U the Kolmogorov backends
    compute: ``"nearest"`` (the control of the nearest node, piecewise constant) or ``"linear"``
    (the table's controls interpolated multilinearly, continuous). ``check``, ``query`` and the C
    export fly the controller that way unless told otherwise. The accurate configuration of a noisy
    problem uses ``"linear"``: its two-grid extrapolation assumes an error that falls like h, which
    the discontinuous nearest-node law breaks (docs/validation.md, "The lookup U is computed for").
    """

    hjb_method: str = "mca-pi"
    bk_method: str = "kolmogorov"
    tol: float = 1e-6
    bk_tol: float = 1e-10
    max_iterations: int = 100_000
    bk_margin: tuple[tuple[str, float, float], ...] | str = ()
    lookup: str = "nearest"

    def __post_init__(self) -> None:
        choice("lookup", self.lookup, LOOKUPS)
        real("tol", self.tol, positive=True)
        real("bk_tol", self.bk_tol, positive=True)
        integer("max_iterations", self.max_iterations, minimum=1)
        for name in ("hjb_method", "bk_method"):
            if not isinstance(getattr(self, name), str):
                raise ArgumentError(f"{name} must be a solver name (a string)")
        if isinstance(self.bk_margin, str):
            if self.bk_margin != AUTO_MARGIN:
                raise ArgumentError(f"bk_margin must be {AUTO_MARGIN!r} or (axis, below, above) "
                                    f"triples, got {self.bk_margin!r}")
            return
        margins = []
        for entry in self.bk_margin:
            if not (isinstance(entry, tuple | list) and len(entry) == 3
                    and isinstance(entry[0], str)):
                raise ArgumentError(f"bk_margin entries must be (axis, below, above), got {entry!r}")
            name = entry[0]
            margins.append((name, *(real(f"bk_margin of axis {name!r}", v, nonnegative=True)
                                    for v in entry[1:])))
        if len({m[0] for m in margins}) != len(margins):
            raise ArgumentError("bk_margin names an axis twice; give one (axis, below, above) each")
        object.__setattr__(self, "bk_margin", tuple(margins))

    @property
    def fixed_margins(self) -> tuple[tuple[str, float, float], ...]:
        """The margins given by hand (none where they are derived)."""
        return () if isinstance(self.bk_margin, str) else self.bk_margin


@dataclass(frozen=True, repr=False)
class SegmentProblem:
    """One segment controller's problem.

    Parameters
    ----------
    grid : Grid
    sde : SDE
    controls : ControlSet
    target : Box or None
        Absorbing with terminal cost 0. ``None`` (no target) is allowed for discounted problems.
    avoid : tuple of Box or HalfSpace
        States in any of these and not in the target are absorbing with cost ``costs.penalty``
        for the HJB. The Kolmogorov equation treats them as ordinary states.
    costs : Costs
    generator : {'ito', 'paper'}
        ``'ito'`` uses the standard generator ``b.grad + 1/2 sigma^2 d2``; ``'paper'`` the literal
        ``sigma^2 d2`` of the paper's eq. (24)-(25), which doubles the diffusion coefficient.
    settings : SolverSettings
    name : str
    source : str, optional
        Problem file it came from, for messages.
    definition : Mapping, optional
        The parsed problem file.
    scheme : Scheme
        How the chain is built: the paper's upwind scheme (default) or semi-Lagrangian.
    """

    grid: Grid
    sde: SDE
    controls: ControlSet
    target: Box | None
    avoid: tuple[Region, ...] = ()
    costs: Costs = field(default_factory=Costs)
    generator: str = "ito"
    settings: SolverSettings = field(default_factory=SolverSettings)
    name: str = "segment"
    source: str | None = None
    definition: Mapping | None = None
    scheme: Scheme = field(default_factory=Scheme)

    def __post_init__(self) -> None:
        for name, kind in (("grid", Grid), ("sde", SDE), ("controls", ControlSet), ("costs", Costs),
                           ("settings", SolverSettings), ("scheme", Scheme)):
            if not isinstance(getattr(self, name), kind):
                raise ArgumentError(f"{name} must be a {kind.__name__}, got "
                                    f"{type(getattr(self, name)).__name__}")
        if not isinstance(self.generator, str) or self.generator not in GENERATORS:
            raise ArgumentError(f"generator must be one of {GENERATORS}, got {self.generator!r}")
        if not isinstance(self.name, str):
            raise ArgumentError(f"name must be a string, got {self.name!r}")
        _check_names(self.grid.names, self.controls.names, tuple(self.sde.params))
        object.__setattr__(self, "avoid", tuple(self.avoid))
        if self.definition is not None:
            object.__setattr__(self, "definition", MappingProxyType(dict(self.definition)))
        if self.target is None and self.costs.discount <= 0:
            raise ArgumentError("a problem without a target needs a positive discount rate")
        for region in (*([self.target] if self.target is not None else []), *self.avoid):
            names = [b[0] for b in region.bounds] if isinstance(region, Box) else [region.axis]
            for n in names:
                self.grid.index(n)
        for name, _, _ in self.settings.fixed_margins:
            if self.grid.axes[self.grid.index(name)].periodic:
                raise ArgumentError(f"bk_margin: axis {name!r} is periodic and has no edge; "
                                    "give margins for bounded axes only")

    def __repr__(self) -> str:
        grid = self.grid
        target = ("no target" if self.target is None else
                  "target box on " + ", ".join(b[0] for b in self.target.bounds))
        source = f", source={self.source!r}" if self.source else ""
        return (f"SegmentProblem({self.name!r}: {'x'.join(map(str, grid.shape))} grid "
                f"({', '.join(grid.names)}), {self.controls.size} controls "
                f"({', '.join(self.controls.names)}), {target}, {len(self.avoid)} avoid "
                f"region{'s' if len(self.avoid) != 1 else ''}, {self.scheme.name} scheme, "
                f"{self.generator} generator{source})")

    def _repr_html_(self) -> str:
        axes = ", ".join(f"{a.name} [{float(a.to_display(a.lo)):g}, {float(a.to_display(a.hi)):g}]"
                         f"{' ' + a.units if a.units else ''} ({a.n}"
                         f"{', periodic' if a.periodic else ''})" for a in self.grid.axes)
        target = ("none" if self.target is None else
                  ", ".join(f"{n} [{lo:g}, {hi:g}]" for n, lo, hi in self.target.bounds))
        return html_table(f"SegmentProblem: {self.name}", [
            ("grid", f"{'x'.join(map(str, self.grid.shape))} = {self.grid.size:,} states"),
            ("axes", axes), ("controls", f"{self.controls.size} ({', '.join(self.controls.names)})"),
            ("target (internal units)", target), ("avoid regions", len(self.avoid)),
            ("scheme", self.scheme.name), ("solvers", f"{self.settings.hjb_method}, "
                                                      f"{self.settings.bk_method}"),
            ("source", self.source or "Python")])

    def __reduce__(self):
        # only the definition travels: cached coordinates and masks are rebuilt on first use, and
        # the read-only mapping of the file's contents becomes a dict
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        if values["definition"] is not None:
            values["definition"] = dict(values["definition"])
        return (_rebuild_problem, (values,))

    @cached_property
    def coordinates(self) -> np.ndarray:
        check_resources(self.grid, self.controls.size, self.scheme.storage)
        return self.grid.coordinates()

    def _over_states(self, mask_of) -> np.ndarray:
        """``mask_of(x)`` for every grid state, in chunks where the coordinates are not held: the
        on-the-fly chain never builds all of them (``ndim`` float64 per state)."""
        if not self.scheme.on_the_fly or "coordinates" in self.__dict__:
            return mask_of(self.coordinates)
        out = np.empty(self.grid.size, dtype=bool)
        for start in range(0, self.grid.size, MASK_CHUNK):
            stop = min(self.grid.size, start + MASK_CHUNK)
            out[start:stop] = mask_of(self.grid.coordinates_of(np.arange(start, stop)))
        return out

    @cached_property
    def deterministic(self) -> bool:
        """Whether the diffusion is 0 at every grid state and control: no noise anywhere."""
        x, memo = self.coordinates, {}
        return not any(np.any(self.sde.diffusion(x, u, self.sde.params, memo))
                       for u in self.controls.values)

    @cached_property
    def target_mask(self) -> np.ndarray:
        if self.target is None:
            return np.zeros(self.grid.size, dtype=bool)
        return self._over_states(lambda x: self.target.contains(self.grid, x))

    @cached_property
    def avoid_mask(self) -> np.ndarray:
        return self._over_states(lambda x: union_contains(self.avoid, self.grid, x)) & \
            ~self.target_mask

    @cached_property
    def _target_faces(self) -> tuple[np.ndarray, np.ndarray]:
        return face_sources(self.grid, self.target_mask)

    @cached_property
    def face_band(self) -> np.ndarray:
        """:func:`occtoolbox.definition.sets.face_band` of this grid and target."""
        return face_band(self.grid, self.target)

    def policy_read_states(self, x: np.ndarray, lookup: str = "nearest") -> np.ndarray:
        """The states at which ``lookup`` (``"nearest"`` or ``"linear"``) of the policy table reads
        it for the states ``x`` (shape ``(ndim, n)``): ``x`` itself, except where it would read a
        target node from outside the target; there a coordinate less than a node outside a face
        is moved onto the last node outside that face (:func:`occtoolbox.definition.sets.face_band`).
        Returns a new array."""
        choice("lookup", lookup, LOOKUPS)  # any other name would read as nearest
        x = np.ascontiguousarray(x, dtype=float)
        out = np.empty_like(x)
        off_faces_all(x, self.face_band, lookup == "linear", out)
        return out

    def flown_policy(self, policy: np.ndarray) -> np.ndarray:
        """``policy`` with every target node next to the outside holding the control of the node
        just outside it (:func:`occtoolbox.definition.sets.face_sources`).

        The HJB and Kolmogorov equations never read a target node's control (the target absorbs),
        so the solvers leave a placeholder there. occtoolbox's own lookups never read it from
        outside either (:meth:`policy_read_states`), but a plain lookup of the saved table would,
        at states up to half a cell outside the box (nearest) or in the cells that straddle a face
        (multilinear);
        with the placeholder a noise-free controller can push the state back out at the face and
        chatter there forever. Returns a new array; ``policy`` is not changed.
        """
        policy = np.array(policy, copy=True)
        faces, sources = self._target_faces
        policy[faces] = policy[sources]
        return policy

    @property
    def diffusion_factor(self) -> float:
        """Coefficient of sigma^2 in the generator's second-order term."""
        return DIFFUSION_FACTORS[self.generator]

    def describe(self) -> dict:
        """Everything that determines the discrete problem, as plain JSON data."""
        return {
            "name": self.name,
            "grid": self.grid.to_dict(),
            "controls": {"names": list(self.controls.names), "values": self.controls.values.tolist(),
                         # only where one is, so that earlier descriptions stay as they were
                         **({"periodic": list(self.controls.periodic)}
                            if any(self.controls.periodic) else {})},
            "dynamics": self.sde.describe(lambda: self.coordinates, self.controls),
            "target": None if self.target is None else self.target.to_dict(),
            "avoid": [r.to_dict() for r in self.avoid],
            "costs": self.costs.describe(),
            "generator": self.generator,
            # only a non-default scheme enters, so upwind problems keep the hashes they had
            **({} if self.scheme.is_default else {"scheme": self.scheme.describe()}),
            # the Kolmogorov backend changes U beyond the solvers' tolerance only when it is the
            # extrapolating one; it enters then, so that a cached controller of the other is not served
            **({} if self.settings.bk_method == "kolmogorov" else {"bk": self.settings.bk_method}),
            **({"bk_margin": self.settings.bk_margin if isinstance(self.settings.bk_margin, str)
                else [list(m) for m in self.settings.bk_margin]}
               if self.settings.bk_margin else {}),
            # U is the expected time of the controller flown this way (nearest: as before)
            **({} if self.settings.lookup == "nearest" else {"lookup": self.settings.lookup}),
        }

    @cached_property
    def hash(self) -> str:
        """SHA-256 of :meth:`describe`: equal hashes mean equal discrete problems."""
        text = json.dumps(self.describe(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def with_(self, **changes) -> SegmentProblem:
        """A copy with fields replaced (dataclasses.replace, keeping validation)."""
        return replace(self, **changes)


def _rebuild_problem(values: dict) -> SegmentProblem:
    return SegmentProblem(**values)
