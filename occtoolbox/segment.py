"""Solved segment controllers: V, the policy and U on the grid, lookups, and save/load."""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .dynamics import ControlSet
from .errors import ArgumentError, ControllerFileError, OutputExistsError
from .grid import Axis, Grid
from .problem import SegmentProblem
from .problem_file import problem_from_dict
from .registry import get_solver
from .result import SolveResult
from .supervisor import conservative_switch_bound

FORMAT = "occtoolbox-controller"
FORMAT_VERSION = 1
LOOKUPS = ("nearest", "linear")


def _digest(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def _description_hash(description: Mapping) -> str:
    text = json.dumps(description, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class SegmentController:
    """A solved segment: cost-to-go V, policy and expected time U, queryable anywhere.

    States passed to :meth:`control`, :meth:`expected_time` and :meth:`value` are in internal units
    (radians), shape ``(ndim,)`` or ``(ndim, n)``. Off-grid states are looked up at the nearest grid
    point (as in the paper) or interpolated multilinearly with periodic wrap-around; bounded axes
    are clipped to the grid (so r beyond R_max uses R_max).
    """

    grid: Grid
    controls: ControlSet
    value_grid: np.ndarray
    policy_grid: np.ndarray
    time_grid: np.ndarray
    problem_hash: str
    description: Mapping
    problem: SegmentProblem | None = None
    stages: Mapping = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = self.grid.size
        for name in ("value_grid", "policy_grid", "time_grid"):
            arr = getattr(self, name)
            if np.shape(arr) != (n,):
                raise ArgumentError(f"{name} must have shape ({n},), got {np.shape(arr)}")

    # ----------------------------------------------------------------- lookups
    def _lookup(self, values: np.ndarray, x, lookup: str) -> np.ndarray:
        if lookup not in LOOKUPS:
            raise ArgumentError(f"lookup must be one of {LOOKUPS}, got {lookup!r}")
        if lookup == "nearest":
            return values[self.grid.nearest_index(x)]
        return self.grid.interpolate(values, x)

    def value(self, x, lookup: str = "nearest") -> np.ndarray:
        """HJB cost-to-go V (includes the avoid penalty: not an expected time)."""
        return self._lookup(self.value_grid, x, lookup)

    def expected_time(self, x, lookup: str = "nearest") -> np.ndarray:
        """Expected time U to the target under the controller."""
        return self._lookup(self.time_grid, x, lookup)

    def control(self, x, lookup: str = "nearest") -> np.ndarray:
        """Control at ``x``: shape ``(n,)`` for a scalar control, ``(n, m)`` otherwise."""
        values = self.controls.values
        if lookup == "nearest":
            out = values[self.policy_grid[self.grid.nearest_index(x)]]
        else:
            out = np.stack([self._lookup(values[self.policy_grid, c], x, lookup)
                            for c in range(values.shape[1])], axis=1)
        return out[:, 0] if values.shape[1] == 1 else out

    @property
    def u_values(self) -> np.ndarray:
        """Control value per grid state (first component)."""
        return self.controls.values[self.policy_grid, 0]

    def parse_state(self, text_or_mapping) -> np.ndarray:
        """A state in the axes' display units, e.g. ``"r=204,phi=0,alpha=0"`` (see Grid.parse_state)."""
        return self.grid.parse_state(text_or_mapping)

    # ----------------------------------------------------------------- summary
    def summary(self, p: float = 0.05) -> dict:
        """States, U range outside the target, and the conservative switch bound of Fig. 3."""
        outside = self.time_grid > 0
        u_max = float(self.time_grid.max())
        u_min = float(self.time_grid[outside].min()) if outside.any() else 0.0
        return {
            "states": int(self.grid.size),
            **{k: dict(v) for k, v in self.stages.items()},
            "U_max": u_max,
            "U_min": u_min,
            "switch_bound": conservative_switch_bound(u_min, u_max, p) if u_min > 0 else None,
        }

    # ----------------------------------------------------------------- files
    def save(self, path: str | Path, overwrite: bool = False) -> Path:
        """Write one ``.npz`` file that embeds the problem description and its hash."""
        path = Path(path)
        if path.exists() and not overwrite:
            raise OutputExistsError(f"{path} exists; pass overwrite=True (CLI: --force) to replace it")
        policy = self.policy_grid.astype(np.int32)
        meta = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "problem_hash": self.problem_hash,
            "description": self.description,
            "definition": None if self.problem is None or self.problem.definition is None
            else _jsonable(self.problem.definition),
            "source": None if self.problem is None else self.problem.source,
            "arrays": _digest(self.value_grid, policy, self.time_grid),
            "stages": {k: dict(v) for k, v in self.stages.items()},
        }
        buffer = io.BytesIO()
        np.savez_compressed(buffer, V=self.value_grid, policy=policy, U=self.time_grid,
                            meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8))
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(buffer.getvalue())
        tmp.replace(path)
        return path

    @classmethod
    def load(cls, path: str | Path, problem: SegmentProblem | None = None) -> SegmentController:
        """Read a saved controller, refusing corrupt, tampered or stale files.

        Parameters
        ----------
        problem : SegmentProblem, optional
            If given, the file must have been solved for exactly this problem (same hash).
        """
        path = Path(path)
        if not path.is_file():
            raise ControllerFileError(f"{path}: no such controller file")
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {k: data[k] for k in ("V", "policy", "U", "meta")}
            meta = json.loads(arrays["meta"].tobytes().decode())
        except (zipfile.BadZipFile, OSError, ValueError, KeyError, EOFError, UnicodeDecodeError) as exc:
            raise ControllerFileError(f"{path}: not a readable occtoolbox controller file ({exc}); "
                                      "solve the problem again") from None
        if meta.get("format") != FORMAT or meta.get("version") != FORMAT_VERSION:
            raise ControllerFileError(f"{path}: unsupported controller format "
                                      f"{meta.get('format')!r} v{meta.get('version')!r}; solve again")
        description = meta["description"]
        if _description_hash(description) != meta["problem_hash"]:
            raise ControllerFileError(f"{path}: the embedded problem does not match its hash "
                                      "(file was modified); solve the problem again")
        if _digest(arrays["V"], arrays["policy"], arrays["U"]) != meta["arrays"]:
            raise ControllerFileError(f"{path}: the stored arrays do not match their checksum "
                                      "(file was modified or corrupted); solve the problem again")
        if problem is not None and problem.hash != meta["problem_hash"]:
            raise ControllerFileError(
                f"{path}: stale controller: it was solved for a different problem "
                f"(hash {meta['problem_hash'][:12]}, expected {problem.hash[:12]}); solve again"
            )
        grid = Grid(tuple(Axis(**a) for a in description["grid"]))
        controls = ControlSet(tuple(description["controls"]["names"]),
                              np.array(description["controls"]["values"], dtype=float))
        if problem is None and meta.get("definition") is not None:
            problem = problem_from_dict(meta["definition"], meta.get("source") or path)
        return cls(grid, controls, arrays["V"], arrays["policy"].astype(np.int64), arrays["U"],
                   meta["problem_hash"], description, problem, meta.get("stages", {}))


def _jsonable(obj):
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def solve_segment(problem: SegmentProblem, method: str | None = None, bk_method: str | None = None,
                  options=None, bk_options=None, progress: bool = False
                  ) -> tuple[SegmentController, SolveResult, SolveResult]:
    """Solve the HJB, then the Kolmogorov equation, and return the controller and both results.

    Parameters
    ----------
    method, bk_method : str, optional
        Registry names; default from ``problem.settings``.
    options, bk_options : SolveOptions, optional
        Default tolerances from ``problem.settings``.
    """
    from .solvers.common import SolveOptions

    settings = problem.settings
    hjb = get_solver(method or settings.hjb_method, kind="hjb")
    bk = get_solver(bk_method or settings.bk_method, kind="policy")
    options = options or SolveOptions(tol=settings.tol, max_iterations=settings.max_iterations,
                                      progress=progress)
    bk_options = bk_options or SolveOptions(tol=settings.bk_tol, max_iterations=5000,
                                            progress=progress)
    hjb_result = hjb.solve(problem, options=options)
    bk_result = bk.solve(problem, policy=hjb_result.policy, options=bk_options)
    controller = SegmentController(
        problem.grid, problem.controls, hjb_result.value, bk_result.policy, bk_result.value,
        problem.hash, problem.describe(), problem,
        {"hjb": hjb_result.summary(), "bk": bk_result.summary()},
    )
    return controller, hjb_result, bk_result
