"""Controllers out of Python: netCDF and zarr through xarray, for the PyData world, and C99 for
an embedded target (:mod:`occtoolbox.export.c`).

Both go through :meth:`SegmentController.to_xarray`. Writes are atomic: the data goes to a temporary
file (netCDF) or folder (zarr) beside the destination and is renamed into place, so an interrupted
export leaves nothing half-written, and an existing destination is replaced only with ``overwrite``.
A folder is replaced only if it is a zarr store this module wrote (:func:`is_exported_zarr`).
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import tempfile
from pathlib import Path

from occtoolbox.core._io import check_output_file
from occtoolbox.errors import ArgumentError, MissingDependencyError, OutputExistsError, OutputPathError
from occtoolbox.export.c import export_c
from occtoolbox.solving.segment import SegmentController

#: netCDF engines in order of preference, with the modules each needs: netCDF-4 (HDF5) files
#: first, then classic netCDF-3 through scipy, which every install has.
NETCDF_ENGINES = ((("h5netcdf", "h5py"), "h5netcdf", "NETCDF4"), (("netCDF4",), "netcdf4", "NETCDF4"),
                  (("scipy",), "scipy", "NETCDF3_64BIT"))


def _need(module: str, what: str) -> None:
    if importlib.util.find_spec(module) is None:
        raise MissingDependencyError(f"{what} needs {module}, which is not installed; install it with "
                                     "pip install 'occtoolbox[export]'")


def _write(write, path: Path) -> None:
    """Run a writer, turning its failures into one message that names the destination."""
    try:
        write()
    except ImportError as exc:
        raise MissingDependencyError(f"writing {path} failed: {exc}; install the writers with pip "
                                     "install 'occtoolbox[export]'") from exc
    except (OSError, ValueError, TypeError) as exc:
        raise OutputPathError(f"writing {path} failed ({type(exc).__name__}: {exc}); nothing was "
                              "written there") from exc


def is_exported_zarr(path: Path) -> bool:
    """Whether the folder ``path`` is a zarr store that :func:`export_controller` wrote: its root
    attributes (``.zattrs``, zarr format 2) name an occtoolbox controller."""
    attrs = Path(path) / ".zattrs"
    try:
        if not attrs.is_file() or attrs.stat().st_size > 16_000_000:
            return False
        data = json.loads(attrs.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return (isinstance(data, dict) and isinstance(data.get("occtoolbox_version"), str)
            and isinstance(data.get("problem_hash"), str)
            and str(data.get("title", "")).startswith("occtoolbox segment controller"))


def export_controller(controller: SegmentController, path: str | Path, format: str = "netcdf",
                      overwrite: bool = False, lookup: str | None = None) -> dict:
    """Write ``controller`` as netCDF (``.nc``), zarr (a folder) or C99 (a folder of
    ``occ_controller.h`` and ``occ_controller.c``, :mod:`occtoolbox.export.c`); returns what was
    written.

    Parameters
    ----------
    lookup : {"nearest", "linear"}, optional
        For ``format="c"``: the lookup ``occ_control`` calls (both are in the file); default the
        controller's own (:attr:`SegmentController.lookup`). netCDF and zarr record it as the
        attribute ``lookup`` and leave the reading to the reader.

    Returns
    -------
    dict
        ``file``, ``format``, ``variables``; ``engine`` (netCDF); ``bytes`` (C).

    Raises
    ------
    OutputExistsError
        If ``path`` exists and ``overwrite`` is False, or it is not occtoolbox's own output.
    MissingDependencyError
        If xarray or the format's writer is not installed.
    """
    if not isinstance(controller, SegmentController):
        raise ArgumentError(f"controller must be a SegmentController (SegmentController.load(path) "
                            f"reads a file), got {type(controller).__name__}")
    if format not in FORMATS:
        raise ArgumentError(f"format must be one of {tuple(FORMATS)}, got {format!r}")
    if not isinstance(path, str | Path):
        raise ArgumentError(f"path must be a file or folder path, got {type(path).__name__}")
    if not str(path).strip():  # Path("") is the working folder, which nobody means by it
        raise ArgumentError("the output path is empty (CLI: --out); give the file or folder to write")
    if format == "c" and lookup is None:
        lookup = controller.lookup
    return FORMATS[format](controller, Path(path), overwrite, lookup)


def _grid_data(format: str, lookup: str | None) -> None:
    """netCDF and zarr hold the grids themselves; the lookup is the reader's."""
    if lookup not in (None, "nearest"):
        raise ArgumentError(f"lookup is an option of format 'c' only; {format} holds the grids, and "
                            "the reader chooses how to look them up")
    _need("xarray", f"export to {format}")


def _export_netcdf(controller: SegmentController, path: Path, overwrite: bool,
                   lookup: str | None) -> dict:
    _grid_data("netcdf", lookup)
    check_output_file(path, overwrite, hint="overwrite=True (CLI: --force)")
    engine = next(((e, f) for m, e, f in NETCDF_ENGINES
                   if all(importlib.util.find_spec(x) for x in m)), None)
    if engine is None:
        raise MissingDependencyError("netCDF export needs h5netcdf, netCDF4 or scipy; install "
                                     "them with pip install 'occtoolbox[export]'")
    dataset = controller.to_xarray()
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        _write(lambda: dataset.to_netcdf(tmp, engine=engine[0], format=engine[1]), path)
        if path.exists() and not overwrite:  # created meanwhile by someone else
            raise OutputExistsError(f"{path} exists; pass overwrite=True (CLI: --force)")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return {"file": str(path), "format": "netcdf", "engine": engine[0],
            "netcdf_format": engine[1], "variables": sorted(dataset.data_vars)}


def _export_zarr(controller: SegmentController, path: Path, overwrite: bool, lookup: str | None) -> dict:
    _grid_data("zarr", lookup)
    _need("zarr", "export to zarr")
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} exists; pass overwrite=True (CLI: --force) to replace it")
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{path} is a file; a zarr store is a folder: give another --out")
    if path.exists() and not is_exported_zarr(path):
        # --force replaces a store this toolbox wrote, never a user's folder
        raise OutputPathError(f"{path} is a folder that occtoolbox did not export (it holds no zarr "
                              "attributes of an occtoolbox controller); nothing was changed there: "
                              "give another --out")
    if not path.parent.is_dir():
        raise OutputPathError(f"the folder {path.parent} does not exist; create it first")
    dataset = controller.to_xarray()
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        # zarr format 2 with consolidated metadata: the layout every zarr reader knows
        _write(lambda: dataset.to_zarr(tmp, mode="w", zarr_format=2, consolidated=True), path)
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return {"file": str(path), "format": "zarr", "variables": sorted(dataset.data_vars)}


#: Each format's writer, by the name ``--format`` takes.
FORMATS = {"netcdf": _export_netcdf, "zarr": _export_zarr, "c": export_c}
