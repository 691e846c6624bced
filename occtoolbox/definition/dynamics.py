"""Controlled SDEs ``dx = f(x, u) dt + g(x, u) dw`` with diagonal diffusion, and finite control sets.

Dynamics are pure vectorised functions: ``drift(x, u, params)`` receives ``x`` of shape ``(ndim, n)``
and one control vector ``u`` of shape ``(m,)``, and returns an array broadcastable to ``(ndim, n)``;
``diffusion`` returns the diagonal of ``g`` in the same shape.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from occtoolbox.core.checks import integer, real, require_memory
from occtoolbox.definition.expressions import Expression
from occtoolbox.errors import ArgumentError, DimensionError

VectorField = Callable[[np.ndarray, np.ndarray, Mapping[str, float]], np.ndarray]


def wrap_angle(a):
    """An angle in radians into ``[-pi, pi)``: ``(a + pi) mod 2 pi - pi``, numpy's mod (the C
    export and the compiled lookups take the same steps)."""
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


@dataclass(frozen=True, repr=False)
class ControlSet:
    """A finite set of control vectors, shape ``(K, m)``, with names for each component.

    ``periodic`` marks the components that are angles in radians (a heading): a linear lookup
    interpolates them along the shorter arc (:func:`wrap_angle`), so that between headings near
    -pi and near pi it gives a heading near pi, not one near 0. Empty: none is.
    """

    names: tuple[str, ...]
    values: np.ndarray
    periodic: tuple[bool, ...] = ()

    def __repr__(self) -> str:
        ranges = ", ".join(f"{n} in [{self.values[:, c].min():.4g}, {self.values[:, c].max():.4g}]"
                           for c, n in enumerate(self.names[:4]))
        more = f", +{len(self.names) - 4} more" if len(self.names) > 4 else ""
        return f"ControlSet({self.values.shape[0]} values: {ranges}{more})"

    def __post_init__(self) -> None:
        if isinstance(self.names, str) or not all(isinstance(n, str) for n in self.names):
            raise ArgumentError(f"control names must be a tuple of strings, got {self.names!r}")
        try:
            values = np.atleast_2d(np.asarray(self.values, dtype=float))
        except (TypeError, ValueError):
            raise ArgumentError("control values must be an array of numbers, shape (K, m)") from None
        if values.shape[1] != len(self.names):
            raise DimensionError(
                f"control values have {values.shape[1]} components but names are {self.names}"
            )
        if values.shape[0] == 0 or not np.all(np.isfinite(values)):
            raise ArgumentError("a control set needs at least one finite control value")
        values.setflags(write=False)
        periodic = tuple(self.periodic) or (False,) * len(self.names)
        if len(periodic) != len(self.names) or not all(isinstance(f, bool) for f in periodic):
            raise ArgumentError(f"periodic must hold one True or False per control component "
                                f"{self.names}, got {self.periodic!r}")
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "periodic", periodic)

    @classmethod
    def from_bounds(cls, bounds: Mapping[str, tuple[float, float, int]],
                    periodic: tuple[bool, ...] = ()) -> ControlSet:
        """Tensor grid of ``n`` evenly spaced values in ``[lo, hi]`` for each named component."""
        counts = []
        for name, (lo, hi, n) in bounds.items():
            counts.append(integer(f"control '{name}': n", n, minimum=1))
            lo, hi = real(f"control '{name}': lo", lo), real(f"control '{name}': hi", hi)
            if hi < lo:
                raise ArgumentError(f"control '{name}': bounds inverted (lo={lo} > hi={hi})")
        total = math.prod(counts)
        require_memory(f"a control set of {total:,} values", 8.0 * total * len(counts) * 4,
                       "use fewer control values (n)")
        axes = [np.linspace(float(lo), float(hi), int(n)) if n > 1 else np.array([0.5 * (lo + hi)])
                for lo, hi, n in bounds.values()]
        mesh = np.meshgrid(*axes, indexing="ij")
        return cls(tuple(bounds), np.stack([m.ravel() for m in mesh], axis=1), periodic)

    @property
    def size(self) -> int:
        return self.values.shape[0]

    @property
    def lower(self) -> np.ndarray:
        return self.values.min(axis=0)

    @property
    def upper(self) -> np.ndarray:
        return self.values.max(axis=0)


@dataclass(frozen=True)
class ExpressionField:
    """A vector field written in the expression language, evaluated on arrays of states.

    An object rather than a closure, so that problems built from files pickle with the standard
    library (for process pools and clusters)."""

    state_names: tuple[str, ...]
    control_names: tuple[str, ...]
    expressions: tuple[Expression, ...]

    def __call__(self, x, u, p, memo: dict | None = None):
        """The field at states ``x`` for control ``u``. Pass one ``memo`` dict to the calls for
        every control of one ``x`` and ``p`` to compute the control-free parts once (same values)."""
        env = dict(p)
        env.update(zip(self.state_names, x, strict=True))
        env.update(zip(self.control_names, np.atleast_1d(u), strict=True))
        n = np.shape(x)[1] if np.ndim(x) == 2 else 1
        # NaN/inf are reported once, by name and state, by the chain builder.
        with np.errstate(all="ignore"):
            if memo is None:
                values = [e.evaluate(env) for e in self.expressions]
            else:
                varying = frozenset(self.control_names)
                values = [e.evaluate_reusing(env, varying, memo) for e in self.expressions]
            return np.stack([np.broadcast_to(v, (n,)) for v in values])


@dataclass(frozen=True, repr=False)
class SDE:
    """Drift and diagonal diffusion of a controlled SDE, with parameter values.

    Use :meth:`from_expressions` for dynamics written in the safe expression language (these also
    compile to CasADi), or pass plain vectorised Python callables.
    """

    drift: VectorField
    diffusion: VectorField
    params: Mapping[str, float] = field(default_factory=dict)
    drift_expressions: tuple[Expression, ...] | None = None
    diffusion_expressions: tuple[Expression, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "params", MappingProxyType(dict(self.params)))

    def __repr__(self) -> str:
        kind = ("expressions" if self.drift_expressions is not None else
                f"callables {getattr(self.drift, '__qualname__', type(self.drift).__name__)}, "
                f"{getattr(self.diffusion, '__qualname__', type(self.diffusion).__name__)}")
        params = ", ".join(f"{k}={v:.4g}" if isinstance(v, (int, float)) else k
                           for k, v in list(self.params.items())[:6])
        more = f", +{len(self.params) - 6} more" if len(self.params) > 6 else ""
        text = f"SDE({kind}; parameters {params or 'none'}{more})"
        return text if len(text) <= 200 else text[:196] + "...)"

    def __reduce__(self):
        # the parameters are held in a read-only mapping, which does not pickle: rebuild from a dict
        return (type(self), (self.drift, self.diffusion, dict(self.params), self.drift_expressions,
                             self.diffusion_expressions))

    @classmethod
    def from_expressions(
        cls,
        state_names: tuple[str, ...],
        control_names: tuple[str, ...],
        drift: tuple[Expression, ...],
        diffusion: tuple[Expression, ...],
        params: Mapping[str, float],
    ) -> SDE:
        return cls(ExpressionField(tuple(state_names), tuple(control_names), tuple(drift)),
                   ExpressionField(tuple(state_names), tuple(control_names), tuple(diffusion)),
                   params, tuple(drift), tuple(diffusion))


    def evaluate(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Drift and diffusion at states ``x`` (``(ndim, n)``) for one control ``u``."""
        shape = x.shape
        b = np.broadcast_to(np.asarray(self.drift(x, u, self.params), dtype=float), shape)
        s = np.broadcast_to(np.asarray(self.diffusion(x, u, self.params), dtype=float), shape)
        return b, s

    def evaluate_controls(self, x: np.ndarray, controls: ControlSet):
        """Drift and diffusion at ``x`` for each control in turn (a generator of ``(b, s)``).

        Expression dynamics compute their control-free parts once for all controls: on the 4-D speed
        intercept (9 controls) that is most of the work. The values are those of :meth:`evaluate`.
        """
        compiled = isinstance(self.drift, ExpressionField) and isinstance(self.diffusion,
                                                                          ExpressionField)
        memo: dict | None = {} if compiled else None
        for u in controls.values:
            if memo is None:
                yield self.evaluate(x, u)
                continue
            shape = x.shape
            yield (np.broadcast_to(self.drift(x, u, self.params, memo), shape),
                   np.broadcast_to(self.diffusion(x, u, self.params, memo), shape))

    def describe(self, x, controls: ControlSet) -> dict:
        """A JSON-able description used in the problem hash. ``x`` is the grid's states, or a
        function giving them: expression dynamics describe themselves without them."""
        if self.drift_expressions is not None and self.diffusion_expressions is not None:
            return {
                "drift": [e.source for e in self.drift_expressions],
                "diffusion": [e.source for e in self.diffusion_expressions],
                "params": dict(sorted(self.params.items())),
            }
        # Python callables cannot be serialised: fingerprint what they compute on the grid.
        x = x() if callable(x) else x
        digest = hashlib.sha256()
        for u in controls.values:
            for arr in self.evaluate(x, u):
                digest.update(np.ascontiguousarray(arr, dtype=np.float64).tobytes())
        return {
            "callable": f"{getattr(self.drift, '__module__', '?')}."
            f"{getattr(self.drift, '__qualname__', '?')}",
            "digest": digest.hexdigest(),
            "params": dict(sorted(self.params.items())),
        }
