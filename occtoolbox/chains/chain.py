"""The Kushner-Dupuis locally consistent Markov chain of a segment problem.

The scheme (:mod:`occtoolbox.definition.scheme`) decides the transitions; this module holds the
chain type, the upwind scheme and the checks every chain passes. The semi-Lagrangian scheme is in
:mod:`occtoolbox.chains.semi_lagrangian`.

Upwind: for every state ``s`` and control ``u`` the chain moves to one of the ``2 * ndim`` grid
neighbours with rates ``lambda_i^+- = c sigma_i^2 / h_i^2 + b_i^+- / h_i`` (``c = 1/2`` for the Ito
generator, 1 for the paper's literal form), holds for ``dt = 1 / sum(lambda)`` and jumps with
``p = lambda dt``. Periodic axes wrap; at a bounded edge the outward rate is dropped, which reflects
the chain. The chain is built once and shared by every solver (value iteration, policy iteration, LP,
Kolmogorov).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from occtoolbox.chains import kernels as chain_kernels
from occtoolbox.chains import semi_lagrangian
from occtoolbox.chains.on_the_fly import build_on_the_fly
from occtoolbox.chains.states import AVOID, TARGET, ByStatus, describe_state
from occtoolbox.definition.problem import SegmentProblem
from occtoolbox.errors import DimensionError, DynamicsError


@dataclass(frozen=True)
class MarkovChain(ByStatus):
    """Transition data, stored per state for cache-friendly sweeps.

    Attributes
    ----------
    prob : ndarray, shape (n, K, J)
        Jump probabilities to the neighbours in :attr:`neighbours` (0 where a rate was dropped);
        ``J = 2 ndim`` for the upwind chain.
    neighbours : ndarray of int, shape (n, J) or (n, K, J)
        Where each jump goes. The upwind chain shares one table ``(n, 2 ndim)`` across controls, in
        the order per axis ``d``: ``2 d`` is ``+h_d``, ``2 d + 1`` is ``-h_d`` (:attr:`structured`).
        The semi-Lagrangian chain's neighbours depend on the control: ``(n, K, J)``.
    dt : ndarray, shape (n, K)
        Holding time; ``inf`` marks a control under which the state cannot move (excluded).
    cost_dt : ndarray, shape (n, K)
        Running cost times ``dt``.
    status : ndarray of int8, shape (n,)
        :data:`INTERIOR`, :data:`TARGET` or :data:`AVOID`.
    penalty, discount : float
    problem_hash : str
        :attr:`SegmentProblem.hash` of the problem it was built from, so that a solver handed a
        chain can refuse one of another problem.
    """

    prob: np.ndarray
    neighbours: np.ndarray
    dt: np.ndarray
    cost_dt: np.ndarray
    status: np.ndarray
    penalty: float
    discount: float
    min_running_cost: float
    shape: tuple[int, ...]
    periodic: tuple[bool, ...]
    problem_hash: str = ""
    step_lengths: int = 1

    @property
    def n_controls(self) -> int:
        """Actions per state: the controls, times :attr:`step_lengths` (action ``a`` is control
        ``a % K`` held for the step of ``Scheme.courants[a // K]``)."""
        return self.dt.shape[1]

    def control_of(self, actions: np.ndarray) -> np.ndarray:
        """The control index of each action (the action itself on a chain of one step length)."""
        return actions if self.step_lengths == 1 else actions % (self.n_controls // self.step_lengths)

    @property
    def structured(self) -> bool:
        """True for a nearest-neighbour stencil shared by all controls (the upwind chain), which the
        multigrid and line smoothers of :mod:`solvers.linear` rely on."""
        return self.neighbours.ndim == 2

    def policy_neighbours(self, policy: np.ndarray) -> np.ndarray:
        """The neighbour table ``(n, J)`` of the jumps a fixed policy makes."""
        if self.structured:
            return self.neighbours
        if self.neighbours.shape[1] == 1:  # the chain of one feedback law: a view, not a copy
            return self.neighbours[:, 0]
        return np.ascontiguousarray(
            np.take_along_axis(self.neighbours, policy.astype(np.int64)[:, None, None], axis=1)[:, 0])

    def control_neighbours(self, k: int) -> np.ndarray:
        """The neighbour table ``(n, J)`` of control ``k``."""
        return self.neighbours if self.structured else self.neighbours[:, k]

    @property
    def nbytes(self) -> int:
        arrays = {id(a): a for a in (self.prob, self.neighbours, self.dt, self.cost_dt, self.status)}
        return sum(a.nbytes for a in arrays.values())  # cost_dt may be dt itself (minimum time)


#: Grids with at least this many states x controls are built by the numba kernels of
#: :mod:`occtoolbox.chains.kernels`; smaller ones by numpy. The kernels compile for about 4 s on first
#: use (once per install, then the numba cache serves), which only pays where numpy takes seconds:
#: numpy needs about 0.65 us per state and control, so 1.6 s on the paper grid's 1.6 M but 8 s on
#: 199 x 144 x 144 x 3, where the kernels take 0.5-0.8 s. Both give identical results.
KERNEL_BUILD_MIN = 4_000_000


def _use_kernels(problem: SegmentProblem) -> bool:
    return problem.grid.size * problem.controls.size >= KERNEL_BUILD_MIN


def neighbour_table(problem: SegmentProblem, kernels: bool | None = None) -> np.ndarray:
    """Flat indices of the ``+-`` neighbours along each axis (self where a bounded edge is hit)."""
    grid = problem.grid
    table = np.empty((grid.size, 2 * grid.ndim), dtype=np.int64)
    if _use_kernels(problem) if kernels is None else kernels:
        chain_kernels.neighbour_table(np.array(grid.shape, dtype=np.int64), grid.periodic, table)
        return table
    idx = np.indices(grid.shape).reshape(grid.ndim, -1)
    flat = np.arange(grid.size)
    for d, axis in enumerate(grid.axes):
        for col, step in ((2 * d, 1), (2 * d + 1, -1)):
            moved = idx.copy()
            k = idx[d] + step
            if axis.periodic:
                moved[d] = np.mod(k, axis.n)
                table[:, col] = np.ravel_multi_index(moved, grid.shape)
            else:
                inside = (k >= 0) & (k < axis.n)
                moved[d] = np.clip(k, 0, axis.n - 1)
                table[:, col] = np.where(inside, np.ravel_multi_index(moved, grid.shape), flat)
    return table


class ControlFields:
    """Drift, diffusion and running cost on the grid, one control at a time, each checked.

    A sequence of ``(b, sigma, c)`` per control, evaluated when iterated, so that a chain build holds
    one control's fields at a time (all of them at once were 648 bytes per state on the 4-D speed
    intercept's 9 controls). Iterating again evaluates again; the control-free parts of expression
    dynamics are computed once (:meth:`occtoolbox.definition.dynamics.SDE.evaluate_controls`).

    Iteration raises
    ----------------
    DynamicsError
        If one is NaN or infinite at a state (the message names it), or diffusion or cost is negative.
    """

    def __init__(self, problem: SegmentProblem):
        self.problem = problem

    def __len__(self) -> int:
        return self.problem.controls.size

    def __iter__(self):
        problem = self.problem
        grid, x = problem.grid, problem.coordinates
        fields = problem.sde.evaluate_controls(x, problem.controls)
        for u, (b, sigma) in zip(problem.controls.values, fields, strict=True):
            c = problem.costs.running_values(problem.sde, grid.names, problem.controls.names, x, u)
            _check_fields(problem, "with control " + str(dict(zip(problem.controls.names, u.tolist(),
                                                                  strict=True))), b, sigma, c)
            yield b, sigma, c


def _check_fields(problem: SegmentProblem, control: str, b, sigma, c) -> None:
    grid = problem.grid
    for name, arr in (("drift", b), ("diffusion", sigma), ("running cost", c[None, :])):
        bad = ~np.isfinite(arr)
        if bad.any():
            d, s = np.argwhere(bad)[0]
            raise DynamicsError(
                f"{name} is {arr[d, s]} at state {describe_state(problem, s)} {control}"
                f"{' (axis ' + grid.names[d] + ')' if arr.shape[0] > 1 else ''}; "
                "fix the dynamics there or shrink the grid to exclude it"
            )
    if (sigma < 0).any() or (c < 0).any():
        what = "diffusion" if (sigma < 0).any() else "running cost"
        s = int(np.argwhere((sigma < 0).any(axis=0) | (c < 0))[0, 0])
        raise DynamicsError(f"{what} is negative at state {describe_state(problem, s)}")


def evaluate_fields(problem: SegmentProblem) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Drift, diffusion and running cost on the grid for every control, checked, all at once (see
    :class:`ControlFields` for one at a time)."""
    return list(ControlFields(problem))


def upwind_transitions(problem: SegmentProblem, fields, dtype=np.float64, kernels: bool | None = None,
                       controls=None):
    """Probabilities ``(n, K, 2 ndim)``, the shared neighbour table ``(n, 2 ndim)`` and holding times.

    Large grids use one numba kernel per control (:func:`chain_kernels.upwind_step`, see
    :data:`KERNEL_BUILD_MIN`; ``kernels`` forces either path). The kernel does numpy's arithmetic in
    numpy's order, so both paths give identical results (tests/test_chain.py). ``controls`` is
    unused: the rates need only the fields.
    """
    grid = problem.grid
    n, ndim, K = grid.size, grid.ndim, len(fields)
    kernels = _use_kernels(problem) if kernels is None else kernels
    prob = np.empty((n, K, 2 * ndim), dtype=dtype)
    dt = np.empty((n, K))
    if kernels:
        shape = np.array(grid.shape, dtype=np.int64)
        for k, (b, sigma, _) in enumerate(fields):
            chain_kernels.upwind_step(np.ascontiguousarray(b, dtype=np.float64),
                                      np.ascontiguousarray(sigma, dtype=np.float64), grid.steps,
                                      problem.diffusion_factor, shape, grid.periodic, prob[:, k],
                                      dt[:, k])
        return prob, neighbour_table(problem, kernels), dt
    h = grid.steps[:, None]
    lower_edge = np.zeros((ndim, n), dtype=bool)
    upper_edge = np.zeros((ndim, n), dtype=bool)
    idx = np.indices(grid.shape).reshape(ndim, -1)
    for d, axis in enumerate(grid.axes):
        if not axis.periodic:
            lower_edge[d] = idx[d] == 0
            upper_edge[d] = idx[d] == axis.n - 1
    for k, (b, sigma, _) in enumerate(fields):
        diff = problem.diffusion_factor * sigma**2 / h**2
        up = diff + np.maximum(b, 0.0) / h
        down = diff + np.maximum(-b, 0.0) / h
        up[upper_edge] = 0.0
        down[lower_edge] = 0.0
        rates = np.empty((n, 2 * ndim))
        rates[:, 0::2] = up.T
        rates[:, 1::2] = down.T
        total = rates.sum(axis=1)
        moving = total > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            dt[:, k] = np.where(moving, 1.0 / total, np.inf)
            prob[:, k, :] = np.where(moving[:, None], rates / total[:, None], 0.0)
    return prob, neighbour_table(problem, kernels), dt


#: Transition builders by scheme name (see :mod:`occtoolbox.definition.scheme`).
TRANSITIONS = {"upwind": upwind_transitions, "semi-lagrangian": semi_lagrangian.transitions}


def build_chain(problem: SegmentProblem, dtype=None):
    """Construct and check the locally consistent chain of ``problem``, by its scheme and storage.

    ``dtype`` of the probabilities defaults to the scheme's ``precision``. A problem with
    ``[scheme] storage = "on-the-fly"`` gets an :class:`~occtoolbox.chains.on_the_fly.OnTheFlyChain`
    (no arrays per control), which the ``-otf`` backends solve.

    Raises
    ------
    DynamicsError
        If drift, diffusion or cost is NaN/inf at a state (the message names it), or if a free state
        cannot move under any control.
    """
    if problem.scheme.on_the_fly:
        return build_on_the_fly(problem)
    fields = ControlFields(problem)
    scheme = problem.scheme
    dtype = scheme.dtype if dtype is None else dtype
    build = TRANSITIONS[scheme.name]
    if scheme.courants:
        # each step length's chain (steps that share their substeps from one path), side by side
        # along the actions
        parts = semi_lagrangian.ladder_transitions(problem, fields, dtype)
        prob, neighbours, dt = (np.concatenate(arrays, axis=1) for arrays in zip(*parts, strict=True))
        del parts
    else:
        prob, neighbours, dt = build(problem, fields, dtype)
    grid, x = problem.grid, problem.coordinates
    K = problem.controls.size
    return _assemble(problem, prob, neighbours, dt, lambda k: problem.costs.running_values(
        problem.sde, grid.names, problem.controls.names, x, problem.controls.values[k % K]),
        scheme.step_lengths)


def policy_chain(problem: SegmentProblem, controls: np.ndarray, dtype=None,
                 along_path=None) -> MarkovChain:
    """The chain of one feedback law: a single "control" per state, ``controls[:, s]`` at state ``s``.

    For the Kolmogorov equation of a policy on a grid other than the one it was solved on (see
    :mod:`solvers.kolmogorov`, ``kolmogorov-richardson``): it holds one control's transitions, not
    K. Needs dynamics and running cost written as expressions, which evaluate with one control
    value per state.

    Parameters
    ----------
    controls : ndarray, shape (m, n)
        The control vector at every grid state.
    along_path : callable, optional
        The feedback law as a function of the state, ``(ndim, n) -> (m, n)``, equal to ``controls``
        at the grid states. The semi-Lagrangian chain's drift then reads it at every point of the
        path it follows, as a flown lookup table is read; the holding time and the noise still come
        from ``controls`` at the state. The upwind chain takes no path, and ignores it.
    """
    x = problem.coordinates
    controls = np.asarray(controls, dtype=float)
    if controls.shape != (problem.controls.values.shape[1], problem.grid.size):
        raise DimensionError(f"controls must have shape ({problem.controls.values.shape[1]}, "
                             f"{problem.grid.size}), got {controls.shape}")
    b, sigma = problem.sde.evaluate(x, controls)
    c = problem.costs.running_values(problem.sde, problem.grid.names, problem.controls.names, x,
                                     controls)
    _check_fields(problem, "under the policy", b, sigma, c)
    dtype = problem.scheme.dtype if dtype is None else dtype
    follow = along_path if along_path is not None and problem.scheme.name == "semi-lagrangian" \
        else controls
    prob, neighbours, dt = TRANSITIONS[problem.scheme.name](problem, [(b, sigma, c)], dtype,
                                                            controls=[follow])
    return _assemble(problem, prob, neighbours, dt, lambda k: c)


def _assemble(problem: SegmentProblem, prob, neighbours, dt, running_cost,
              step_lengths: int = 1) -> MarkovChain:
    """The chain from its transitions: costs (``running_cost(k)`` per control), status, checks."""
    moving = np.isfinite(dt)
    if _is_one(problem.costs.running):
        # minimum time: c dt is dt itself (inf where nothing moves), so the two share one array
        cost_dt = dt
    else:
        cost_dt = np.empty_like(dt)
        for k in range(dt.shape[1]):
            cost_dt[:, k] = np.where(moving[:, k], running_cost(k) * np.where(moving[:, k],
                                                                             dt[:, k], 0.0), np.inf)
    if cost_dt is not dt and chain_cost_is_zero(cost_dt) and problem.costs.discount <= 0:
        raise DynamicsError("the running cost is 0 at every state and control and there is no "
                            "discount, so every policy costs 0; use running = 1 for minimum time")
    grid = problem.grid
    status = np.zeros(grid.size, dtype=np.int8)
    status[problem.avoid_mask] = AVOID
    status[problem.target_mask] = TARGET
    chain = MarkovChain(
        prob, neighbours, dt, cost_dt, status, float(problem.costs.penalty),
        float(problem.costs.discount), _min_running_cost(problem, cost_dt, dt),
        grid.shape, tuple(bool(a.periodic) for a in grid.axes), problem.hash, step_lengths,
    )
    check_consistency(chain, problem)
    return chain


def _is_one(running) -> bool:
    return isinstance(running, (int, float)) and float(running) == 1.0


def chain_cost_is_zero(cost_dt: np.ndarray) -> bool:
    finite = np.isfinite(cost_dt)
    return bool(finite.any() and not np.any(cost_dt[finite] > 0))


def _min_running_cost(problem: SegmentProblem, cost_dt: np.ndarray, dt: np.ndarray) -> float:
    if cost_dt is dt:  # minimum time: the rate is 1 wherever something moves
        return 1.0 if np.isfinite(dt).any() else 0.0
    finite = np.isfinite(dt)
    with np.errstate(invalid="ignore"):
        rate = np.where(finite, cost_dt / np.where(finite, dt, 1.0), np.inf)
    return float(rate.min()) if finite.any() else 0.0


def check_consistency(chain: MarkovChain, problem: SegmentProblem) -> None:
    """Local-consistency checks: probabilities in [0, 1] summing to 1, finite dt for some control."""
    p = chain.prob
    moving = np.isfinite(chain.dt)
    if chain.dt.size >= KERNEL_BUILD_MIN:  # one pass instead of three
        p_min, p_max, sum_error = chain_kernels.probability_extremes(p, chain.dt)
    else:
        p_min, p_max = p.min(), p.max()
        sum_error = np.abs(np.where(moving, p.sum(axis=2), 1.0) - 1.0).max()
    if p_min < 0 or p_max > 1 + 1e-12:
        raise DynamicsError("transition probabilities left [0, 1]; this is a bug, please report it")
    tol = 1e-6 if p.dtype == np.float32 else 1e-12
    if sum_error > tol:
        raise DynamicsError("transition probabilities do not sum to 1; this is a bug, please report it")
    stuck = chain.free_mask(hjb=False) & ~moving.any(axis=1)
    if stuck.any():
        s = int(np.argmax(stuck))
        raise DynamicsError(
            f"state {describe_state(problem, s)} cannot move under any control (zero drift and "
            "diffusion): dt is infinite. Add diffusion there, or include the state in the target"
        )
