"""Solved segment controllers: V, the policy and U on the grid, lookups, and save/load."""

from __future__ import annotations

import hashlib
import json
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from occtoolbox.chains.chain import MarkovChain, build_chain
from occtoolbox.core._html import html_table
from occtoolbox.core._io import check_output_file, npz_bytes, write_atomic
from occtoolbox.core.checks import choice, require_memory
from occtoolbox.core.table_kernels import ANGLE_CANCELLED
from occtoolbox.definition.dynamics import ControlSet, wrap_angle
from occtoolbox.definition.grid import Axis, Grid
from occtoolbox.definition.problem import LOOKUPS, SegmentProblem
from occtoolbox.definition.problem_file import problem_from_dict
from occtoolbox.errors import (
    ArgumentError,
    ControllerFileError,
    DimensionError,
    MissingDependencyError,
    OcctError,
)
from occtoolbox.solving.options import SolveOptions
from occtoolbox.solving.registry import get_solver
from occtoolbox.solving.result import CONVERGED, SolveResult
from occtoolbox.supervision.bounds import conservative_switch_bound

FORMAT = "occtoolbox-controller"
#: Version 3 adds the a posteriori error estimate of U per state (NaN where the Kolmogorov backend
#: gives none); version 2 files, without it, still load. Both: one digest over the metadata
#: (definition included) and the arrays.
FORMAT_VERSION = 3
#: The arrays of a controller file, their dtypes, and the members of its zip archive, per version.
ARRAYS = {"V": np.dtype("<f8"), "policy": np.dtype("<i4"), "U": np.dtype("<f8"),
          "U_error": np.dtype("<f8")}
VERSION_ARRAYS = {2: ("V", "policy", "U"), 3: tuple(ARRAYS)}
MEMBERS = {v: frozenset(f"{k}.npy" for k in (*names, "meta")) for v, names in VERSION_ARRAYS.items()}
#: Largest metadata member (problem description and definition as JSON), bytes.
MAX_META_BYTES = 4_000_000
META_KEYS = {"format", "version", "problem_hash", "description", "definition", "source", "digest",
             "stages"}


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _digest(meta: Mapping, arrays: Mapping[str, np.ndarray]) -> str:
    """SHA-256 over the metadata (all but the digest itself) and every array's dtype, shape and
    bytes: any edit to a controller file, the embedded definition included, changes it."""
    h = hashlib.sha256()
    h.update(_canonical({k: v for k, v in meta.items() if k != "digest"}))
    version = meta.get("version")
    names = VERSION_ARRAYS.get(version, ARRAYS) if isinstance(version, int) else ARRAYS
    for name in names:
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _description_hash(description: Mapping) -> str:
    text = json.dumps(description, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True, repr=False)
class SegmentController:
    """A solved segment: cost-to-go V, policy and expected time U, queryable anywhere.

    States passed to :meth:`control`, :meth:`expected_time` and :meth:`value` are in internal units
    (radians), shape ``(ndim,)`` or ``(ndim, n)``. Off-grid states are looked up at the nearest grid
    point (as in the paper) or interpolated multilinearly with periodic wrap-around; bounded axes
    are clipped to the grid (so r beyond R_max uses R_max).

    With its problem given, :meth:`control` never reads a target node from outside the target:
    where its lookup would, it reads the policy at the last node outside each face the state lies
    beyond (:meth:`SegmentProblem.policy_read_states`), so a state outside the target never reads
    a control that no solver chose, and beside the target's edges and corners it reads the node
    on its own side of each face. The table's entries at the face
    nodes hold the controls of the nodes just outside them (:meth:`SegmentProblem.flown_policy`),
    for plain lookups of the saved table.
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
    error_grid: np.ndarray | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.grid, Grid) or not isinstance(self.controls, ControlSet):
            raise ArgumentError("grid must be a Grid and controls a ControlSet")
        n = self.grid.size
        for name in ("value_grid", "policy_grid", "time_grid"):
            arr = np.asarray(getattr(self, name))
            if arr.shape != (n,):
                raise DimensionError(f"{name} must have shape ({n},), got {arr.shape}")
            if name != "policy_grid":
                if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
                    raise ArgumentError(f"{name} must hold real numbers, got an array of {arr.dtype}")
                arr = arr.astype(float, copy=False)
            object.__setattr__(self, name, arr)
        if self.error_grid is not None:
            error = np.asarray(self.error_grid, dtype=float)
            if error.shape != (n,):
                raise DimensionError(f"error_grid must have shape ({n},), got {error.shape}")
            if np.any(error < 0):
                raise ArgumentError("error_grid holds error estimates: they cannot be negative")
            object.__setattr__(self, "error_grid", error)
        policy = self.policy_grid
        if not np.issubdtype(policy.dtype, np.integer) or (
                n and (policy.min() < 0 or policy.max() >= self.controls.size)):
            # a negative index would silently wrap to the last control
            raise ArgumentError(f"policy_grid must hold control indices in [0, {self.controls.size})")
        if self.problem is not None and self.problem.target is not None:
            # lookups next to the target read its face nodes, where the solvers leave a placeholder
            object.__setattr__(self, "policy_grid", self.problem.flown_policy(policy))

    def _name_and_times(self) -> tuple[str, float, float]:
        """The problem's name and the range of U outside the target, for the reprs."""
        outside = self.time_grid > 0
        U_min = float(self.time_grid[outside].min()) if outside.any() else 0.0
        name = self.description.get("name", "segment") if self.description else "segment"
        return name, U_min, float(self.time_grid.max())

    def __repr__(self) -> str:
        name, U_min, U_max = self._name_and_times()
        return (f"SegmentController({name!r}: {'x'.join(map(str, self.grid.shape))} grid "
                f"({', '.join(self.grid.names)}), {self.controls.size} controls, U in "
                f"[{U_min:.4g}, {U_max:.4g}] outside the target, problem hash "
                f"{self.problem_hash[:12]})")

    # ----------------------------------------------------------------- lookups
    def _lookup(self, values: np.ndarray, x, lookup: str) -> np.ndarray:
        choice("lookup", lookup, LOOKUPS)
        if lookup == "nearest":
            return values[self.grid.nearest_index(x)]
        return self.grid.interpolate(values, x)

    def value(self, x, lookup: str = "nearest") -> np.ndarray:
        """HJB cost-to-go V (includes the avoid penalty: not an expected time)."""
        return self._lookup(self.value_grid, x, lookup)

    def expected_time(self, x, lookup: str = "nearest") -> np.ndarray:
        """Expected time U to the target under the controller."""
        return self._lookup(self.time_grid, x, lookup)

    def expected_time_error(self, x, lookup: str = "nearest") -> np.ndarray | None:
        """The a posteriori estimate of U's error at ``x``, in time units, looked up as U is.

        ``None`` when the Kolmogorov backend gave none (``kolmogorov`` solves one grid; the
        estimate comes from ``kolmogorov-richardson``'s two). NaN where the estimate is missing.
        """
        if self.error_grid is None:
            return None
        return self._lookup(self.error_grid, x, lookup)

    @property
    def lookup(self) -> str:
        """How this controller is flown: the lookup of the policy its U was computed for
        (``[solver] lookup``; ``"nearest"`` for files that do not say)."""
        if self.problem is not None:
            return self.problem.settings.lookup
        return str((self.description or {}).get("lookup", "nearest"))

    def control(self, x, lookup: str | None = None) -> np.ndarray:
        """Control at ``x``: shape ``(n,)`` for a scalar control, ``(n, m)`` otherwise; read with
        ``lookup``, by default the controller's own (:attr:`lookup`)."""
        values = self.controls.values
        lookup = self.lookup if lookup is None else lookup
        choice("lookup", lookup, LOOKUPS)
        if self.problem is not None:  # off the target's faces, as every flight reads the table
            x = self.problem.policy_read_states(self.grid.as_points(x), lookup)
        if lookup == "nearest":
            out = values[self.policy_grid[self.grid.nearest_index(x)]]
        else:
            index, weight = self.grid.corner_weights(x)
            out = np.stack([_corner_sum(values[self.policy_grid, c], index, weight, angle)
                            for c, angle in enumerate(self.controls.periodic)], axis=1)
        return out[:, 0] if values.shape[1] == 1 else out

    @property
    def u_values(self) -> np.ndarray:
        """Control value per grid state (first component)."""
        return self.controls.values[self.policy_grid, 0]

    def parse_state(self, text_or_mapping) -> np.ndarray:
        """A state in the axes' display units, e.g. ``"r=204,phi=0,alpha=0"`` (see Grid.parse_state)."""
        return self.grid.parse_state(text_or_mapping)

    def _repr_html_(self) -> str:
        name, U_min, U_max = self._name_and_times()
        error = self.error_summary()
        return html_table(f"SegmentController: {name}", [
            ("grid", f"{'x'.join(map(str, self.grid.shape))} ({', '.join(self.grid.names)})"),
            ("controls", self.controls.size),
            ("U outside the target", f"[{U_min:.4g}, {U_max:.4g}]"),
            ("V", f"[{float(np.min(self.value_grid)):.4g}, {float(np.max(self.value_grid)):.4g}]"),
            ("U error estimate", "none (bk = 'kolmogorov')" if error is None else
             f"median {error['median']:.3g}, 90% within {100 * error['relative_p90']:.2g}% of U"),
            ("problem hash", self.problem_hash[:12])])

    def plot(self, what: str = "U", slices=None, paths=None, control: str | None = None):
        """A matplotlib Figure of V, U, the error estimate or the policy on a 2-D slice of the grid.

        ``slices`` (``{axis: value}`` in file units) cuts every axis but two at its nearest node;
        ``paths`` (:func:`occtoolbox.verification.closed_loop.closed_loop_paths`) are drawn over it. See
        :func:`occtoolbox.plots.slices.controller_figure`.
        """
        from occtoolbox.plots.slices import controller_figure

        return controller_figure(self, what, slices, paths, control)

    # ----------------------------------------------------------------- exports
    def to_xarray(self):
        """The controller as an :class:`xarray.Dataset`, for the PyData tools (netCDF, zarr, plots).

        Variables ``V``, ``U`` and ``policy`` (the control index), and one variable per control
        component holding its value, on dimensions named after the axes; coordinates in the axes'
        display units (degrees for angle axes), with ``units`` and ``periodic`` attributes. The
        dataset's attributes hold the problem's name, hash, source, scheme, control set, the
        occtoolbox version and the full problem description as JSON, so that an exported file
        still says what it was solved for.

        Raises
        ------
        MissingDependencyError
            If xarray is not installed (``pip install 'occtoolbox[export]'``).
        """
        try:
            import xarray as xr
        except ImportError:
            raise MissingDependencyError("to_xarray needs xarray, which is not installed; install it "
                                         "with pip install 'occtoolbox[export]'") from None
        from occtoolbox._version import __version__

        U = self.time_grid
        bad = int(np.sum(~np.isfinite(U))), int(np.sum(U < 0))
        if infinite_u_allowed(self.problem, U):
            bad = (0, 0)
        if any(bad):
            # an exported file travels without the solve's messages: it must not carry such a U
            raise ArgumentError(f"U is NaN or infinite at {bad[0]:,} states and negative at {bad[1]:,}: "
                                "the controller's solve did not converge (it was saved with "
                                "--allow-unconverged); solve it again before exporting it")
        dims = self.grid.names
        shape = self.grid.shape
        coords = {}
        for axis in self.grid.axes:
            coords[axis.name] = (axis.name, axis.to_display(axis.points),
                                 {"units": axis.units, "periodic": int(axis.periodic),
                                  "long_name": f"{axis.name} grid coordinate"})
        data = {
            "V": (dims, self.value_grid.reshape(shape),
                  {"long_name": "HJB cost-to-go V (avoid penalty included)"}),
            "U": (dims, self.time_grid.reshape(shape),
                  {"long_name": "expected time to the target under the policy (backward "
                   "Kolmogorov)"}),
            "policy": (dims, self.policy_grid.astype(np.int32).reshape(shape),
                       {"long_name": "index into the control set",
                        "control_names": ",".join(self.controls.names)}),
        }
        if self.error_grid is not None:
            data["U_error"] = (dims, self.error_grid.reshape(shape),
                               {"long_name": "a posteriori estimate of the error of U (time units)"})
        for c, name in enumerate(self.controls.names):
            data[f"control_{name}"] = (dims, self.controls.values[self.policy_grid, c].reshape(shape),
                                       {"long_name": f"control {name} of the policy"})
        description = self.description or {}
        attrs = {
            "title": f"occtoolbox segment controller {description.get('name', 'segment')!r}",
            "problem_name": str(description.get("name", "segment")),
            "problem_hash": self.problem_hash,
            "source": (self.problem.source if self.problem is not None and self.problem.source
                       else ""),
            "scheme": (self.problem.scheme.name if self.problem is not None else
                       str(description.get("scheme", {}).get("name", "upwind"))),
            "control_names": ",".join(self.controls.names),
            "control_values": json.dumps(self.controls.values.tolist()),
            # the feedback law U is the expected time of: read the policy this way
            "lookup": self.lookup,
            "occtoolbox_version": __version__,
            "description": json.dumps(_jsonable(description), sort_keys=True),
            "stages": json.dumps(_jsonable({k: dict(v) for k, v in self.stages.items()})),
        }
        return xr.Dataset(data, coords=coords, attrs=attrs)

    # ----------------------------------------------------------------- summary
    def summary(self, p: float = 0.05) -> dict:
        """States, U range outside the target, and the conservative switch bound of Fig. 3."""
        outside = self.time_grid > 0
        U_max = float(self.time_grid.max())
        U_min = float(self.time_grid[outside].min()) if outside.any() else 0.0
        return {
            "states": int(self.grid.size),
            **{k: dict(v) for k, v in self.stages.items()},
            "U_max": U_max,
            "U_min": U_min,
            "switch_bound": (conservative_switch_bound(U_min, U_max, p)
                             if 0 < U_min and np.isfinite(U_max) else None),
            "U_error": self.error_summary(),
        }

    def error_summary(self) -> dict | None:
        """Quantiles of the a posteriori error estimate of U over the states outside the target,
        absolute and relative to U (``None`` without an estimate)."""
        if self.error_grid is None:
            return None
        outside = (self.time_grid > 0) & np.isfinite(self.error_grid)
        if not outside.any():
            return None
        error = self.error_grid[outside]
        relative = error / self.time_grid[outside]
        return {"max": float(error.max()), "median": float(np.median(error)),
                "relative_median": float(np.median(relative)),
                "relative_p90": float(np.quantile(relative, 0.9))}

    # ----------------------------------------------------------------- files
    def save(self, path: str | Path, overwrite: bool = False) -> Path:
        """Write one ``.npz`` file that embeds the problem description, its definition and a digest.

        The write is atomic (a unique temporary file, fsync, rename). Without ``overwrite`` an
        existing file is never replaced, even by a concurrent writer: exactly one of two racing
        saves wins and the other raises :class:`~occtoolbox.errors.OutputExistsError`.
        """
        path = check_output_file(path, overwrite, hint="overwrite=True (CLI: --force)")
        arrays = {"V": np.asarray(self.value_grid, dtype="<f8"),
                  "policy": np.asarray(self.policy_grid, dtype="<i4"),
                  "U": np.asarray(self.time_grid, dtype="<f8"),
                  "U_error": (np.full(self.grid.size, np.nan) if self.error_grid is None else
                              np.asarray(self.error_grid, dtype="<f8"))}
        meta = {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "problem_hash": self.problem_hash,
            "description": _jsonable(self.description),
            "definition": None if self.problem is None or self.problem.definition is None
            else _jsonable(self.problem.definition),
            "source": None if self.problem is None else self.problem.source,
            "stages": _jsonable({k: dict(v) for k, v in self.stages.items()}),
        }
        meta["digest"] = _digest(meta, arrays)
        content = npz_bytes({**arrays, "meta": np.frombuffer(_canonical(meta), dtype=np.uint8)})
        return write_atomic(path, content, overwrite=overwrite)

    @classmethod
    def load(cls, path: str | Path, problem: SegmentProblem | None = None) -> SegmentController:
        """Read a saved controller, refusing corrupt, tampered, oversized or stale files.

        Everything is checked before it is used: the archive's members, the metadata's schema,
        the array shapes against the described grid (from the zip headers, before decompressing),
        one digest over metadata and arrays, the embedded definition against the problem hash, and
        the policy indices against the control set. Every failure raises
        :class:`~occtoolbox.errors.ControllerFileError`.

        Parameters
        ----------
        problem : SegmentProblem, optional
            If given, the file must have been solved for exactly this problem (same hash).
        """
        path = Path(path)
        if path.is_dir():
            raise ControllerFileError(f"{path} is a folder, not a controller file; give the .npz "
                                      "file that occtoolbox solve wrote")
        if not path.is_file():
            raise ControllerFileError(f"{path}: no such controller file")
        try:
            return _read_controller(cls, path, problem)
        except ControllerFileError:
            raise
        except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile,
                RecursionError, OverflowError, OcctError) as exc:
            raise ControllerFileError(f"{path}: not a valid occtoolbox controller file "
                                      f"({type(exc).__name__}: {str(exc)[:200]}); solve the problem "
                                      "again") from None


def _corner_sum(table: np.ndarray, index: np.ndarray, weight: np.ndarray, angle: bool) -> np.ndarray:
    """Multilinear interpolation from the corner indices and weights of ``Grid.corner_weights``,
    summed corner by corner as ``Grid.interpolate`` sums them.

    An angle is the direction of the weighted sum of its corners' unit vectors, wrapped into
    ``[-pi, pi)``: between two corners that lies on the shorter arc, and it does not depend on
    which corner comes first. (Turning from the first corner's value, as before, put the mean of
    135 and -135 degrees, seen from a third corner at 11 degrees, at 0 instead of 180, and a boat
    steered that way at a target's corner never arrived.) Where the vectors cancel, the heaviest
    corner's value is taken.
    """
    values = table[index]
    if not angle:
        out = np.zeros(index.shape[0])
        for corner in range(index.shape[1]):
            out += weight[:, corner] * values[:, corner]
        return out
    cos_sum = np.zeros(index.shape[0])
    sin_sum = np.zeros(index.shape[0])
    for corner in range(index.shape[1]):
        cos_sum += weight[:, corner] * np.cos(values[:, corner])
        sin_sum += weight[:, corner] * np.sin(values[:, corner])
    heaviest = values[np.arange(index.shape[0]), np.argmax(weight, axis=1)]
    cancelled = np.hypot(cos_sum, sin_sum) <= ANGLE_CANCELLED
    return wrap_angle(np.where(cancelled, heaviest, np.arctan2(sin_sum, cos_sum)))


def _bad(path, why: str) -> ControllerFileError:
    return ControllerFileError(f"{path}: {why}; solve the problem again to get a valid file")


def _read_controller(cls, path: Path, problem: SegmentProblem | None) -> SegmentController:
    if not zipfile.is_zipfile(path):
        raise _bad(path, "not an occtoolbox controller file (it is not a zip archive)")
    with zipfile.ZipFile(path) as archive:
        infos = {i.filename: i for i in archive.infolist()}
        if "meta.npy" not in infos or not set(infos) <= MEMBERS[FORMAT_VERSION]:
            raise _bad(path, f"unexpected archive members {sorted(infos)[:8]} (expected "
                       f"{sorted(MEMBERS[FORMAT_VERSION])})")
        if infos["meta.npy"].file_size > MAX_META_BYTES:
            raise _bad(path, f"metadata of {infos['meta.npy'].file_size:,} bytes is larger than "
                       f"{MAX_META_BYTES:,}")
        raw = _read_member(archive, "meta.npy", np.dtype("u1"), None, MAX_META_BYTES)
        meta = json.loads(raw.tobytes().decode())
        grid, controls = _check_meta(path, meta)  # the version too: it says which members to expect
        members = MEMBERS[meta["version"]]
        if set(infos) != members:
            raise _bad(path, f"unexpected archive members {sorted(infos)[:8]} (expected "
                       f"{sorted(members)} for format v{meta['version']})")
        grid, controls = _check_meta(path, meta)
        n = grid.size
        require_memory(f"controller file {path} ({n:,} states)", 4 * 8 * n,
                       "check that it is the right file")
        arrays = {}
        for name in VERSION_ARRAYS[meta["version"]]:
            dtype = ARRAYS[name]
            member = f"{name}.npy"
            # the uncompressed size, from the zip directory, before anything is inflated
            if infos[member].file_size > n * dtype.itemsize + 4096:
                raise _bad(path, f"array {name} holds {infos[member].file_size:,} bytes, more than "
                           f"{n:,} states need")
            arrays[name] = _read_member(archive, member, dtype, (n,), n * dtype.itemsize + 4096)
    if _digest(meta, arrays) != meta["digest"]:
        raise _bad(path, "its contents do not match their digest (the file was modified or "
                   "corrupted)")
    if _description_hash(meta["description"]) != meta["problem_hash"]:
        raise _bad(path, "the embedded problem does not match its hash (the file was modified)")
    if problem is not None and problem.hash != meta["problem_hash"]:
        raise ControllerFileError(
            f"{path}: stale controller: it was solved for a different problem "
            f"(hash {meta['problem_hash'][:12]}, expected {problem.hash[:12]}); solve again"
        )
    policy = arrays["policy"].astype(np.int64)
    if policy.size and (policy.min() < 0 or policy.max() >= controls.size):
        raise _bad(path, f"policy indices outside [0, {controls.size})")
    if not np.all(np.isfinite(arrays["V"])):
        raise _bad(path, "array V holds NaN or infinite values")
    error = arrays.get("U_error")
    if error is not None and (np.any(error < 0) or np.any(np.isinf(error))):
        raise _bad(path, "array U_error holds negative or infinite estimates")
    if error is not None and np.isnan(error).all():
        error = None  # solved by a backend that gives no estimate
    if problem is None and meta["definition"] is not None:
        try:
            problem = problem_from_dict(meta["definition"], meta["source"] or path)
        except OcctError as exc:
            raise _bad(path, f"its embedded problem definition is invalid ({exc})") from None
        if problem.hash != meta["problem_hash"]:
            raise _bad(path, "its embedded problem definition does not match the problem it was "
                       "solved for (the definition was edited)")
    if not (np.all(np.isfinite(arrays["U"])) or infinite_u_allowed(problem, arrays["U"])):
        raise _bad(path, "array U holds NaN or infinite values")
    return cls(grid, controls, arrays["V"], policy, arrays["U"], meta["problem_hash"],
               meta["description"], problem, meta["stages"], error)



def _read_member(archive: zipfile.ZipFile, member: str, dtype: np.dtype, shape, limit: int):
    """One ``.npy`` member: header checked against ``dtype`` and ``shape`` before the data is read,
    and never more than ``limit`` bytes inflated."""
    with archive.open(member) as fh:
        version = np.lib.format.read_magic(fh)
        readers = {(1, 0): np.lib.format.read_array_header_1_0,
                   (2, 0): np.lib.format.read_array_header_2_0}
        if version not in readers:
            raise ValueError(f"unsupported .npy version {version} in {member}")
        got_shape, fortran, got_dtype = readers[version](fh, max_header_size=10_000)
        if got_dtype != dtype or fortran or len(got_shape) != 1 or \
                (shape is not None and tuple(got_shape) != shape):
            raise ValueError(f"{member} is {got_dtype}{tuple(got_shape)}, expected {dtype}"
                             f"{shape if shape is not None else '(n,)'}")
        count = int(got_shape[0])
        if count * dtype.itemsize > limit:
            raise ValueError(f"{member} is larger than {limit:,} bytes")
        data = fh.read(count * dtype.itemsize)
        if len(data) != count * dtype.itemsize:
            raise ValueError(f"{member} is truncated")
        return np.frombuffer(data, dtype=dtype).copy()


def _check_meta(path, meta) -> tuple[Grid, ControlSet]:
    """Schema of the metadata; returns the described grid and control set."""
    if not isinstance(meta, dict):
        raise _bad(path, "its metadata is not a JSON object")
    if meta.get("format") != FORMAT:
        raise _bad(path, f"unsupported format {str(meta.get('format'))[:40]!r}")
    if meta.get("version") not in VERSION_ARRAYS or isinstance(meta.get("version"), bool):
        raise _bad(path, f"controller format v{str(meta.get('version'))[:10]} is not the format "
                   f"v{sorted(VERSION_ARRAYS)} this occtoolbox reads (saved by another version)")
    if set(meta) != META_KEYS:
        raise _bad(path, f"metadata keys {sorted(map(str, meta))[:10]} are not {sorted(META_KEYS)}")
    for key, kinds in (("problem_hash", str), ("digest", str), ("description", dict),
                       ("definition", (dict, type(None))), ("source", (str, type(None))),
                       ("stages", dict)):
        if not isinstance(meta[key], kinds):
            raise _bad(path, f"metadata '{key}' has the wrong type ({type(meta[key]).__name__})")
    description = meta["description"]
    axes = description.get("grid")
    controls = description.get("controls")
    if not (isinstance(axes, list) and axes and all(isinstance(a, dict) for a in axes)
            and isinstance(controls, dict)):
        raise _bad(path, "its problem description has no valid grid or control set")
    try:
        grid = Grid(tuple(Axis(**a) for a in axes))
        names, values = controls.get("names"), controls.get("values")
        if not (isinstance(names, list) and isinstance(values, list)):
            raise ArgumentError("control names and values must be lists")
        control_set = ControlSet(tuple(names), np.array(values, dtype=float),
                                 tuple(controls.get("periodic", ())))
    except (OcctError, TypeError, ValueError) as exc:
        raise _bad(path, f"its problem description is invalid ({str(exc)[:200]})") from None
    return grid, control_set


def _jsonable(obj):
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def solve_segment(problem: SegmentProblem, method: str | None = None, bk_method: str | None = None,
                  options: SolveOptions | None = None, bk_options: SolveOptions | None = None,
                  progress: bool = False, chain: MarkovChain | None = None
                  ) -> tuple[SegmentController, SolveResult, SolveResult]:
    """Solve the HJB, then the Kolmogorov equation, and return the controller and both results.

    The chain is built once (unless given) and handed to both backends.

    Parameters
    ----------
    method, bk_method : str, optional
        Registry names; default from ``problem.settings``. A backend that cannot take the problem
        is refused before any work, with the reason.
    options, bk_options : SolveOptions, optional
        Default tolerances from ``problem.settings``.
    chain : MarkovChain, optional
        ``build_chain(problem)``, if the caller has it already.
    """
    settings = problem.settings
    hjb = get_solver(method or settings.hjb_method, kind="hjb", problem=problem)
    bk = get_solver(bk_method or settings.bk_method, kind="policy", problem=problem)
    options = options or SolveOptions(tol=settings.tol, max_iterations=settings.max_iterations,
                                      progress=progress)
    bk_options = bk_options or SolveOptions(
        tol=settings.bk_tol, progress=progress,
        # GMRES iterations for the stored chain; sweeps, which converge more slowly, on the fly
        max_iterations=settings.max_iterations if problem.scheme.on_the_fly else 5000)
    chain = chain if chain is not None else build_chain(problem)
    hjb_result = hjb.solve(problem, chain, options=options)
    if not bk.reads_chain(problem):
        chain = None  # freed before a backend that builds its own (0.3 GB on the accurate intercept)
    if problem.target is not None:
        # Gauss-Seidel on the on-the-fly chain starts from V, which is U wherever the avoid set is
        # out of reach in a minimum-time problem; GMRES on the stored chain starts from 0, as always
        minimum_time = isinstance(problem.costs.running, (int, float)) and problem.costs.running == 1
        start = hjb_result.value if problem.scheme.on_the_fly and minimum_time else None
        # on a chain of several step lengths, the actions: each control with the step it holds
        held = hjb_result.info.get("actions", hjb_result.policy)
        bk_result = bk.solve(problem, held, chain, options=bk_options, value0=start)
    else:  # a discounted problem: U = inf solves the Kolmogorov equation with no target, exactly
        bk_result = SolveResult(bk.name, np.full(problem.grid.size, np.inf), hjb_result.policy, 0,
                                0.0, 0.0, CONVERGED, NO_TARGET_MESSAGE)
    controller = SegmentController(
        problem.grid, problem.controls, hjb_result.value, bk_result.policy, bk_result.value,
        problem.hash, problem.describe(), problem,
        {"hjb": hjb_result.summary(), "bk": bk_result.summary()},
        bk_result.info.get("error_estimate"),
    )
    return controller, hjb_result, bk_result


#: The Kolmogorov stage of a problem without a target: there is no time to a target to expect.
NO_TARGET_MESSAGE = ("no target: U is infinite everywhere (a discounted problem has V and a policy, "
                     "and no expected time to a target)")

def infinite_u_allowed(problem, U) -> bool:
    """Whether U may be +inf everywhere: only for a problem without a target (NO_TARGET_MESSAGE),
    never as the sign of a solve that went wrong."""
    return problem is not None and problem.target is None and bool(np.all(np.isposinf(U)))


#: A controller is refused when fewer than this fraction of its free states can expect to avoid the
#: avoid set (V below the penalty M).
MIN_REACHING_FRACTION = 0.5


def unusable_reasons(controller: SegmentController, hjb: SolveResult, bk: SolveResult) -> list[str]:
    """Why a freshly solved controller must not be used or saved as if fine (empty if usable).

    A solve that did not converge, non-finite values, or a controller whose cheapest course from
    most states ends in the avoid set (V >= M) is unusable.
    """
    reasons = [f"the {stage} solve did not converge: {res.message}"
               for stage, res in (("HJB", hjb), ("Kolmogorov", bk)) if not res.success]
    for name, values in (("V", controller.value_grid), ("U", controller.time_grid)):
        if name == "U" and infinite_u_allowed(controller.problem, values):
            continue
        if not np.all(np.isfinite(values)):
            reasons.append(f"{name} is NaN or infinite at {int((~np.isfinite(values)).sum()):,} states")
    problem = controller.problem
    if problem is not None and problem.avoid and problem.costs.penalty > 0:
        free = ~(problem.target_mask | problem.avoid_mask)
        if free.any():
            reaching = float(np.mean(controller.value_grid[free] < problem.costs.penalty))
            if reaching < MIN_REACHING_FRACTION:
                reasons.append(
                    f"only {100 * reaching:.1f}% of the free states expect to reach the target "
                    f"before the avoid set (V < M = {problem.costs.penalty:g}); check the target, "
                    "the avoid set and the controls")
    return reasons
