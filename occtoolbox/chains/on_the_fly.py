"""The on-the-fly upwind chain: the stored chain's transitions, computed wherever a sweep reads them.

The stored upwind chain keeps ``(2 ndim + 2)`` numbers per state and control: 400-900 bytes a state
on the shipped 3-D and 4-D problems, which caps a 24 GB machine at about 16^6 states in 6-D. This
chain keeps the status of each state (one byte) and recomputes a transition from the drift and
diffusion whenever a Bellman or Kolmogorov update needs it. The dynamics are compiled from the
problem's expressions into a numba module written to the cache folder
(:func:`occtoolbox.core.generated.load_generated`), with the kernels of
:mod:`occtoolbox.chains.on_the_fly_kernels` beside them, so that each process after the first finds
the machine code in numba's cache.

It is the same chain: each probability, holding time and cost is computed by the stored build's
arithmetic, so a solve gives the stored chain's numbers (tests/test_on_the_fly.py). It costs the
dynamics' evaluation in every sweep: where the chain fits in memory, the stored one is faster
(docs/performance.md, "On-the-fly transitions").
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from occtoolbox._version import __version__
from occtoolbox.chains import on_the_fly_kernels
from occtoolbox.chains.states import AVOID, TARGET, ByStatus, describe_state
from occtoolbox.core.generated import load_generated
from occtoolbox.definition.expressions import Expression, python_source
from occtoolbox.definition.problem import SegmentProblem
from occtoolbox.errors import ArgumentError, DynamicsError

__all__ = ["OnTheFlyChain", "build_on_the_fly", "can_build"]


@dataclass(frozen=True, repr=False)
class OnTheFlyChain(ByStatus):
    """The upwind chain of a problem, without its arrays: :attr:`kernels` computes them.

    Attributes
    ----------
    status : ndarray of int8, shape (n,)
        :data:`~occtoolbox.chains.chain.INTERIOR`, ``TARGET`` or ``AVOID``.
    geometry : tuple
        What the kernels need besides the dynamics: see :mod:`occtoolbox.chains.on_the_fly_kernels`.
    kernels : module
        The generated module: the kernels of :mod:`~occtoolbox.chains.on_the_fly_kernels` compiled
        with this problem's drift, diffusion and running cost.
    """

    status: np.ndarray
    penalty: float
    discount: float
    min_running_cost: float
    shape: tuple[int, ...]
    periodic: tuple[bool, ...]
    geometry: tuple
    kernels: ModuleType
    problem_hash: str = ""
    structured = True

    def __repr__(self) -> str:
        return (f"OnTheFlyChain({'x'.join(map(str, self.shape))} states x {self.n_controls} "
                f"controls, {self.nbytes / self.n_states:.1f} bytes a state)")

    @property
    def n_controls(self) -> int:
        return self.geometry[5].shape[0]

    @property
    def nbytes(self) -> int:
        return self.status.nbytes + sum(a.nbytes for a in self.geometry if hasattr(a, "nbytes"))

    def rows(self, states) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The stored chain's rows at ``states``: ``prob (m, K, J)``, ``neighbours (m, J)``,
        ``dt (m, K)`` and ``cost_dt (m, K)``, as :class:`~occtoolbox.chains.chain.MarkovChain`
        holds them."""
        states = np.atleast_1d(np.asarray(states, dtype=np.int64))
        if states.size and (states.min() < 0 or states.max() >= self.n_states):
            raise ArgumentError(f"states must be flat indices in [0, {self.n_states})")
        J, K = 2 * len(self.shape), self.n_controls
        prob = np.empty((states.size, K, J))
        neighbours = np.empty((states.size, J), dtype=np.int64)
        dt = np.empty((states.size, K))
        cost_dt = np.empty((states.size, K))
        self.kernels.transitions(states, self.geometry, prob, neighbours, dt, cost_dt)
        return prob, neighbours, dt, cost_dt


def can_build(problem: SegmentProblem) -> tuple[bool, str]:
    """Whether the dynamics and running cost compile: they must be written as expressions."""
    sde = problem.sde
    if sde.drift_expressions is None or sde.diffusion_expressions is None:
        return False, ("storage 'on-the-fly' compiles the dynamics, so they must be written as "
                       "expressions (a problem file, or SDE.from_expressions), not Python callables")
    if not isinstance(problem.costs.running, (int, float, Expression)):
        return False, ("storage 'on-the-fly' compiles the running cost, so it must be a number or "
                       "an expression")
    return True, ""


def _dynamics_source(problem: SegmentProblem) -> tuple[str, int]:
    """``_fields`` and ``_control_table`` of the problem, in Python, for the generated module.

    The parts of drift, diffusion and cost that use no control are computed once per state, before
    the loop over controls (the paper's four sines and cosines); those that use a control but no
    state are tabulated once per control when the chain is built (a boat's ``cos(heading)``).
    """
    sde, names, controls = problem.sde, problem.grid.names, problem.controls.names
    split = {"varying": frozenset(controls), "hoisted": {}, "fixed": frozenset(names),
             "tabulated": {}}
    body = []
    for d, (drift, diffusion) in enumerate(zip(sde.drift_expressions, sde.diffusion_expressions,
                                               strict=True)):
        body.append(f"        b[k, {d}] = {python_source(drift, **split)}")
        body.append(f"        s[k, {d}] = {python_source(diffusion, **split)}")
    running = problem.costs.running
    cost = python_source(running, **split) if isinstance(running, Expression) else \
        repr(float(running))
    body.append(f"        c[k] = {cost}")
    params = [f"    v_{n} = {float(v)!r}" for n, v in sorted(sde.params.items())]
    lines = ['@njit(inline="always", error_model="numpy")',
             "def _fields(x, geometry, k_lo, k_hi, b, s, c):",
             "    controls, t_ = geometry[5], geometry[7]"]
    lines += [f"    v_{n} = x[{d}]" for d, n in enumerate(names)]
    lines += params
    lines += [f"    {name} = {source}" for source, name in split["hoisted"].items()]
    lines.append("    for k in range(k_lo, k_hi):")
    lines += [f"        v_{n} = controls[k, {c}]" for c, n in enumerate(controls)]
    lines += body
    lines += ["", "", '@njit(cache=True, error_model="numpy")', "def _control_table(controls, t_):",
              *params, "    for k in range(controls.shape[0]):"]
    lines += [f"        v_{n} = controls[k, {c}]" for c, n in enumerate(controls)]
    lines += [f"        t_[k, {column}] = {source}" for source, column in split["tabulated"].items()]
    lines.append("    return len(t_)")  # a body even where nothing is tabulated
    return "\n".join(lines) + "\n", len(split["tabulated"])


_IN_PROCESS: dict[str, ModuleType] = {}


def _kernels(dynamics: str) -> ModuleType:
    """The template's kernels with ``dynamics`` (:func:`_dynamics_source`) as one module: from the
    cache folder, or, where that cannot be written, compiled in this process only."""
    template = inspect.getsource(on_the_fly_kernels)
    text = (f"# The on-the-fly chain of the problems with these dynamics, generated by occtoolbox "
            f"{__version__} from occtoolbox/chains/on_the_fly_kernels.py: do not edit.\n"
            + template + "\n\n# The problem's dynamics, compiled from its expressions.\n\n"
            + dynamics)
    module = load_generated("occtoolbox_on_the_fly", text)
    if module is not None:
        return module
    if text not in _IN_PROCESS:  # no file for numba's cache: compile here, uncached
        module = ModuleType("occtoolbox_on_the_fly_in_process")
        exec(compile(text.replace("cache=True", "cache=False"), "<on-the-fly chain>", "exec"),
             module.__dict__)
        _IN_PROCESS[text] = module
    return _IN_PROCESS[text]


def _geometry(problem: SegmentProblem, kernels: ModuleType, columns: int) -> tuple:
    grid = problem.grid
    nodes = np.concatenate([axis.points for axis in grid.axes]).astype(np.float64)
    offsets = np.cumsum([0] + [axis.n for axis in grid.axes[:-1]]).astype(np.int64)
    controls = np.ascontiguousarray(problem.controls.values, dtype=np.float64)
    table = np.zeros((controls.shape[0], max(1, columns)))
    kernels._control_table(controls, table)
    return (np.array(grid.shape, dtype=np.int64), np.array(grid.periodic, dtype=np.bool_),
            np.ascontiguousarray(grid.steps, dtype=np.float64), nodes, offsets, controls,
            float(problem.diffusion_factor), table)


def build_on_the_fly(problem: SegmentProblem) -> OnTheFlyChain:
    """The on-the-fly chain of ``problem``, after one pass over every state and control that checks
    what :func:`~occtoolbox.chains.chain.build_chain` checks.

    Raises
    ------
    ArgumentError
        If the dynamics or running cost are Python callables (:func:`can_build`).
    DynamicsError
        If drift, diffusion or cost is NaN or infinite at a state, diffusion or cost is negative, a
        free state cannot move under any control, or every policy costs 0.
    """
    ok, why = can_build(problem)
    if not ok:
        raise ArgumentError(why)
    dynamics, columns = _dynamics_source(problem)
    kernels = _kernels(dynamics)
    geometry = _geometry(problem, kernels, columns)
    status = np.zeros(problem.grid.size, dtype=np.int8)
    status[problem.avoid_mask] = AVOID
    status[problem.target_mask] = TARGET
    chunks = -(-status.size // on_the_fly_kernels.CHUNK)
    found = np.full((chunks, 7), -1, dtype=np.int64)
    lowest, positive = kernels.survey(status, geometry, found)
    _raise_found(problem, found)
    if not positive.any() and problem.costs.discount <= 0:
        raise DynamicsError("the running cost is 0 at every state and control and there is no "
                            "discount, so every policy costs 0; use running = 1 for minimum time")
    low = float(lowest.min()) if lowest.size else math.inf
    return OnTheFlyChain(status, float(problem.costs.penalty), float(problem.costs.discount),
                         low if math.isfinite(low) else 0.0, problem.grid.shape,
                         tuple(bool(a.periodic) for a in problem.grid.axes), geometry, kernels,
                         problem.hash)


_WHAT = ("drift", "diffusion", "running cost")


def _raise_found(problem: SegmentProblem, found: np.ndarray) -> None:
    """The first defect the survey found, as the stored build reports it."""
    names = problem.grid.names
    hit = found[found[:, 0] >= 0]
    if hit.size:
        s, k, d, what = (int(v) for v in hit[0, :4])
        control = dict(zip(problem.controls.names, problem.controls.values[k].tolist(), strict=True))
        raise DynamicsError(f"{_WHAT[what]} is not finite at state {describe_state(problem, s)} "
                            f"with control {control}"
                            f"{' (axis ' + names[d] + ')' if what < 2 and len(names) > 1 else ''}; "
                            "fix the dynamics there or shrink the grid to exclude it")
    hit = found[found[:, 4] >= 0]
    if hit.size:
        raise DynamicsError(f"{_WHAT[int(hit[0, 5])]} is negative at state "
                            f"{describe_state(problem, int(hit[0, 4]))}")
    hit = found[found[:, 6] >= 0]
    if hit.size:
        raise DynamicsError(
            f"state {describe_state(problem, int(hit[0, 6]))} cannot move under any control (zero "
            "drift and diffusion): dt is infinite. Add diffusion there, or include the state in the "
            "target")
