"""How a segment problem's SDE becomes a Markov chain: the discretisation scheme and its options.

Two locally consistent schemes (Kushner and Dupuis, 2001) are offered:

``upwind``
    Jumps to the ``2 ndim`` grid neighbours with the upwind rates of the paper. Cheap and monotone, but
    it adds a numerical diffusion of about ``|b_i| h_i / 2`` on every axis.
``semi-lagrangian``
    Follows the drift for a step ``tau`` of several cells, splits the noise into ``+-`` points and
    interpolates them multilinearly to the grid (Camilli and Falcone, 1995). Its interpolation
    diffusion is ``theta (1 - theta) h^2 / tau``, smaller by about the Courant number. The target is
    tested on the path itself, not only at grid nodes.

Both produce a :class:`occtoolbox.chains.chain.MarkovChain`, so every solver runs on either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from itertools import pairwise

import numpy as np

from occtoolbox.core.checks import choice, integer, real
from occtoolbox.errors import ArgumentError

SCHEME_NAMES = ("upwind", "semi-lagrangian")
#: Storage of the jump probabilities: float64, or float32 for grids that would not fit otherwise.
PRECISIONS = {"double": np.float64, "single": np.float32}
#: Where the transitions live: in arrays built once (``stored``), or computed inside the solvers'
#: kernels from the compiled drift and diffusion at every use (``on-the-fly``, upwind only), which
#: stores nothing per control.
STORAGES = ("stored", "on-the-fly")
#: courant, max_step and substeps of a default Scheme (the upwind scheme takes no options).
_DEFAULT_OPTIONS = (3.0, None, 4)


@dataclass(frozen=True)
class Scheme:
    """Discretisation scheme of the chain (``[scheme]`` in a problem file).

    Parameters
    ----------
    name : {'upwind', 'semi-lagrangian'}
    courant : float
        Semi-Lagrangian only: cells the drift crosses in one step on the axis it crosses fastest.
        Larger steps mean less interpolation diffusion but a coarser time discretisation.
    max_step : float, optional
        Semi-Lagrangian only: largest step ``tau`` (time units), for states where drift and noise are
        nearly zero.
    substeps : int
        Semi-Lagrangian only: midpoint-rule steps that follow the drift within one ``tau``; the target
        and avoid sets are tested after each.
    precision : {'double', 'single'}
        Storage of the jump probabilities, either scheme. ``'single'`` (float32) halves the chain's
        largest array. The solvers then solve the chain as stored, in float64 arithmetic, and their
        error bounds hold for it; rounding each probability to float32 moves V by about
        ``1e-7`` times the expected number of jumps, relative (docs/performance.md measures it).
    storage : {'stored', 'on-the-fly'}
        ``'stored'`` builds the chain's arrays once (``(2 ndim + 2)`` numbers per state and control).
        ``'on-the-fly'`` recomputes each transition from the drift and diffusion, compiled from the
        problem's expressions, whenever a sweep needs it: the same chain, about 40 bytes per state
        instead of hundreds, at the price of evaluating the dynamics in every sweep
        (:mod:`occtoolbox.chains.on_the_fly`). Upwind scheme only.
    courants : tuple of float
        Semi-Lagrangian only, stored transitions: the chain offers every control held for a step of
        each of these Courant numbers, and the HJB picks the pair (a step length is then part of
        the action). Long steps cross many cells between two interpolations, so the numerical
        diffusion, ``h^2 / tau`` per unit time, shrinks where the control stays put; short ones
        keep the switches sharp. Empty (the default): one step, ``courant``. The chain holds
        ``len(courants)`` times the transitions (docs/method.md, "Step lengths").
    """

    name: str = "upwind"
    courant: float = 3.0
    max_step: float | None = None
    substeps: int = 4
    precision: str = "double"
    storage: str = "stored"
    courants: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.name, str):
            raise ArgumentError(f"scheme name must be a string, got {self.name!r}")
        choice("scheme", self.name, SCHEME_NAMES)
        object.__setattr__(self, "courant", real("scheme courant", self.courant, positive=True))
        if self.courant > 50:
            raise ArgumentError(f"scheme courant must be at most 50 cells, got {self.courant:g}")
        if self.max_step is not None:
            object.__setattr__(self, "max_step",
                               real("scheme max_step", self.max_step, positive=True))
        object.__setattr__(self, "substeps", integer("scheme substeps", self.substeps, minimum=1,
                                                     maximum=MAX_SUBSTEPS))
        choice("scheme precision", self.precision, tuple(PRECISIONS))
        choice("scheme storage", self.storage, STORAGES)
        if self.storage == "on-the-fly" and self.name != "upwind":
            raise ArgumentError("scheme storage 'on-the-fly' computes the upwind chain only; set "
                                "name = \"upwind\" (accuracy = \"fast\") or storage = \"stored\"")
        if self.storage == "on-the-fly" and self.precision != "double":
            raise ArgumentError("scheme precision applies to stored transitions; an on-the-fly chain "
                                "stores none, so remove precision")
        object.__setattr__(self, "courants", _ladder(self.courants))
        if self.courants and (self.name != "semi-lagrangian" or self.on_the_fly):
            raise ArgumentError("scheme courants offers several step lengths to the stored "
                                "semi-lagrangian chain only; set name = \"semi-lagrangian\" and "
                                "storage = \"stored\", or remove courants")
        if self.name == "upwind" and self._options() != _DEFAULT_OPTIONS:
            raise ArgumentError("courant, max_step and substeps apply to the semi-lagrangian "
                                "scheme only; remove them or set name = \"semi-lagrangian\"")

    @property
    def on_the_fly(self) -> bool:
        return self.storage == "on-the-fly"

    def _options(self) -> tuple:
        return (self.courant, self.max_step, self.substeps)

    @property
    def is_default(self) -> bool:
        return self.name == "upwind" and self.precision == "double"

    @property
    def dtype(self) -> type:
        """numpy type of the stored jump probabilities."""
        return PRECISIONS[self.precision]

    def describe(self) -> dict:
        """Plain data for the problem hash (precision only where it is not the default, so that
        existing problems keep their hashes)."""
        described = {"name": self.name, "courant": self.courant,
                     "max_step": None if self.max_step is None else self.max_step,
                     "substeps": self.substeps}
        if self.precision != "double":
            described["precision"] = self.precision
        if self.courants:
            described["courants"] = list(self.courants)
        return described

    @property
    def step_lengths(self) -> int:
        """How many step lengths the chain offers per control (1 unless ``courants``)."""
        return max(len(self.courants), 1)

    def with_courant(self, courant: float) -> Scheme:
        """This scheme with one step length, ``courant`` (a rung of :attr:`courants`), followed by
        at least one substep a cell: a long step tested against the avoid set and the target only
        at ``substeps`` points cut through them (the paper intercept without noise, from (44.0,
        -22°, 114°): V 23% under T* with 4 substeps on the rung of 32 cells, 0.3% with 32)."""
        return replace(self, courant=courant, courants=(),
                       substeps=max(self.substeps, min(MAX_SUBSTEPS, math.ceil(courant))))

    def step_cap(self) -> float:
        return math.inf if self.max_step is None else self.max_step


#: The most midpoint substeps a step may take.
MAX_SUBSTEPS = 64
#: At most this many step lengths: each multiplies the chain's memory and the HJB's work.
MAX_COURANTS = 8


def _ladder(courants) -> tuple[float, ...]:
    """``courants`` as a strictly increasing tuple of Courant numbers in (0, 50]."""
    if isinstance(courants, (str, bytes)) or not hasattr(courants, "__iter__"):
        raise ArgumentError(f"scheme courants must be a list of Courant numbers, e.g. [1, 2, 4, 8, "
                            f"16, 32]; got {courants!r}")
    values = tuple(real("scheme courants", c, positive=True) for c in courants)
    if len(values) > MAX_COURANTS:
        raise ArgumentError(f"scheme courants takes at most {MAX_COURANTS} step lengths, got "
                            f"{len(values)}")
    if any(c > 50 for c in values):
        raise ArgumentError(f"scheme courants must be at most 50 cells, got {max(values):g}")
    if any(b <= a for a, b in pairwise(values)):
        raise ArgumentError(f"scheme courants must increase, got {list(values)}")
    return values
