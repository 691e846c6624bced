"""Safe output: paths checked before work starts, atomic and create-exclusive writes, and stdout
kept for the one JSON object."""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import sys
import tempfile
import zipfile
import zlib
from pathlib import Path

import numpy as np

from occtoolbox._version import __version__
from occtoolbox.errors import OutputExistsError, OutputPathError

#: What every file occtoolbox writes carries, so that ``--force`` replaces only the toolbox's own
#: files: the PNG ``Software`` text, the controller archive's ``meta.npy`` format, the netCDF and
#: JSON ``occtoolbox_version`` key.
SOFTWARE = f"occtoolbox {__version__}"
_SNIFF = 1 << 16  # bytes read to recognise a file: the PNG text chunks and HDF5 root attributes


#: zlib level of the controller archive: level 1 writes it in about 0.6 of the time of
#: numpy.savez_compressed's 6 (0.20 s against 0.34 s on the paper controller), 0.6% larger.
ARCHIVE_LEVEL = 1
#: A member is deflated only where deflating samples of it saves at least this fraction: the
#: policy, U_error and other tables of few distinct values (the paper controller's policy and
#: U_error shrink by 98% and more, in 3 and 6 ms), not tables of doubles (V and U shrink by 24% and
#: 9%, in 83 and 100 ms). Stored, those cost 19% more file (8.3 MB against 7.0 MB) and save 0.18 s.
DEFLATE_GAIN = 0.5
#: Four samples of this many bytes, spread over the member, decide.
SAMPLE_BYTES = 1 << 16


def _worth_deflating(data: memoryview) -> bool:
    if len(data) <= 4 * SAMPLE_BYTES:
        samples = [data]
    else:
        step = (len(data) - SAMPLE_BYTES) // 3
        samples = [data[i * step:i * step + SAMPLE_BYTES] for i in range(4)]
    raw = sum(len(sample) for sample in samples)
    packed = sum(len(zlib.compress(sample, ARCHIVE_LEVEL)) for sample in samples)
    return packed <= (1.0 - DEFLATE_GAIN) * raw


def npz_bytes(arrays: dict) -> bytes:
    """The ``.npz`` archive of ``arrays`` (names to ndarrays), as ``numpy.savez_compressed`` writes
    it except that a member deflating would not shrink by :data:`DEFLATE_GAIN` is stored as it is
    (a table of doubles, say); ``numpy.load`` and ``zipfile`` read both kinds as usual."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", allowZip64=True) as archive:
        for name, array in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
            with member.getbuffer() as data:  # a view, not a copy: a 5-D table is 120 MB
                deflate = _worth_deflating(data)
                archive.writestr(zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0)),
                                 data, compress_type=zipfile.ZIP_DEFLATED if deflate else
                                 zipfile.ZIP_STORED, compresslevel=ARCHIVE_LEVEL if deflate else None)
    return buffer.getvalue()


def is_own_file(path: str | Path) -> bool:
    """Whether ``path`` is a file that occtoolbox wrote (a controller, a figure, a netCDF export or
    a results JSON), recognised by its content, never by its name."""
    path = Path(path)
    try:
        if not path.is_file():
            return False
        with open(path, "rb") as fh:
            head = fh.read(_SNIFF)
        if head.startswith(b"/* occtoolbox "):  # the generated C files (export --format c)
            return True
        if head.startswith(b"\x89PNG\r\n\x1a\n"):
            return b"tEXtSoftware\x00occtoolbox" in head
        if head.startswith(b"\x89HDF\r\n\x1a\n"):
            return b"occtoolbox_version" in head
        if head.startswith(b"PK"):
            with zipfile.ZipFile(path) as archive, archive.open("meta.npy") as meta:
                return b'"occtoolbox-controller"' in meta.read(_SNIFF)
        if head.lstrip().startswith(b"{"):
            data = json.loads(path.read_text())
            return isinstance(data, dict) and isinstance(data.get("occtoolbox_version"), str)
    except (OSError, KeyError, ValueError, UnicodeDecodeError, zipfile.BadZipFile):
        return False
    return False


def _refuse_foreign(path: Path, hint: str) -> None:
    if not is_own_file(path):
        raise OutputExistsError(f"{path} exists and is not a file occtoolbox wrote; {hint} replaces "
                                "only occtoolbox's own files: choose another name, or move that "
                                "file away yourself")


@contextlib.contextmanager
def stdout_to_stderr():
    """Redirect file descriptor 1 (C/C++ printf included) to stderr for the duration."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        os.dup2(2, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def check_output_file(path: str | Path, overwrite: bool, hint: str = "--force",
                      example: str = "controller.npz", replace_any: bool = False) -> Path:
    """Check, before any work, that ``path`` can be written as a file (``example`` names such a
    file in the message for a folder).

    Raises
    ------
    OutputPathError
        If the path is a folder, its folder does not exist, or the folder is not writable.
    OutputExistsError
        If the file exists and ``overwrite`` is false, or it is not a file occtoolbox wrote
        (:func:`is_own_file`) and ``replace_any`` is false: the callers that face a user leave it
        so; :func:`write_atomic` sets it, its callers having checked already.
    """
    path = Path(path)
    if path.is_dir():
        raise OutputPathError(f"{path} is a folder; give a file name inside it, such as "
                              f"{path / example}")
    parent = path.parent
    if not parent.is_dir():
        raise OutputPathError(f"{path}: the folder {parent} does not exist; create it first or "
                              "choose another path")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise OutputPathError(f"{path}: the folder {parent} is not writable; choose another path")
    if path.exists() and not overwrite:
        raise OutputExistsError(f"{path} exists; pass {hint} to overwrite it or choose another file")
    if path.exists() and not replace_any:
        _refuse_foreign(path, hint)
    return path


def check_output_folder(path: str | Path, names, overwrite: bool) -> Path:
    """Check, before any work, that the folder ``path`` can hold the files ``names``."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise OutputPathError(f"{path} exists and is not a folder; give a folder for the outputs")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputPathError(f"{path}: {parent} is a file, not a folder")
            if not os.access(parent, os.W_OK | os.X_OK) and not path.exists():
                raise OutputPathError(f"{path}: cannot create it inside {parent} (not writable)")
            break
    if path.is_dir():
        if not os.access(path, os.W_OK | os.X_OK):
            raise OutputPathError(f"{path} is not writable; choose another folder")
        existing = [n for n in names if (path / n).exists()]
        if existing and not overwrite:
            raise OutputExistsError(f"{path} already holds {', '.join(existing)}; pass --force to "
                                    "overwrite or --out to choose another folder")
        folders = [n for n in names if (path / n).is_dir()]
        if folders:
            raise OutputPathError(f"{path / folders[0]} is a folder; move it away")
        for name in existing:
            _refuse_foreign(path / name, "--force")
    return path


def _read_umask() -> int:
    mask = os.umask(0)  # reading the umask means setting it: done once, at import, before threads
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def write_atomic(path: str | Path, data: bytes, overwrite: bool = False) -> Path:
    """Write ``data`` to ``path`` so that readers see the old file or the whole new one, never part.

    The bytes go to a uniquely named temporary file in the same folder, are flushed to disk
    (fsync), and then take the final name. Without ``overwrite`` the final step is a hard link,
    which fails if the name exists: of two racing writers exactly one wins and the other gets
    :class:`OutputExistsError`. A user's own ``<name>.tmp`` is never touched.
    """
    path = check_output_file(path, overwrite, replace_any=True)  # the caller checked what it replaces
    try:
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    except OSError as exc:
        raise _write_failed(path, exc) from None
    try:
        # mkstemp makes the file private (0600); a result file gets the mode any new file gets here
        os.chmod(tmp, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        if overwrite:
            os.replace(tmp, path)
        else:
            _link_exclusive(tmp, path)
        _fsync_folder(path.parent)
    except OSError as exc:
        if isinstance(exc, OutputExistsError):
            raise
        raise _write_failed(path, exc) from None
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
    return path


def _write_failed(path: Path, exc: OSError) -> OutputPathError:
    """A write that failed (disk full, quota, I/O error): one line, and the old file is intact."""
    return OutputPathError(f"writing {path} failed ({exc.strerror or exc}); nothing was written "
                           "and any file there before is unchanged: free space or choose another "
                           "path")


def _link_exclusive(tmp: str, path: Path) -> None:
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise OutputExistsError(f"{path} exists (another process wrote it first); pass --force to "
                                "overwrite it or choose another file") from None
    except OSError:  # a file system without hard links: claim the name exclusively, then replace
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        except FileExistsError:
            raise OutputExistsError(f"{path} exists (another process wrote it first); pass --force "
                                    "to overwrite it or choose another file") from None
        os.replace(tmp, path)


def _fsync_folder(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every platform can open a folder
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def new_figure(nrows: int = 1, ncols: int = 1, **kwargs):
    """A matplotlib Figure and its axes, as ``pyplot.subplots`` gives them, made with the object
    API: no pyplot state to leak in a long session, and no backend chosen for the caller (a
    notebook keeps its inline backend; a PNG is written by ``savefig`` with any backend)."""
    from matplotlib.figure import Figure

    layout = {k: kwargs.pop(k) for k in ("sharex", "sharey", "squeeze") if k in kwargs}
    fig = Figure(**kwargs)
    return fig, fig.subplots(nrows, ncols, **layout)


def save_figure(fig, path: str | Path) -> Path:
    """Lay out a matplotlib figure and write it as PNG atomically (the caller has already checked
    whether an existing file may be replaced)."""
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110, metadata={"Software": SOFTWARE})
    return write_atomic(path, buffer.getvalue(), overwrite=True)


def strict_json(obj):
    """``obj`` as plain JSON data: numpy scalars and arrays become numbers and lists, and every
    non-finite number (NaN, +-inf) becomes ``null``, so that any JSON reader accepts the output."""
    if isinstance(obj, dict):
        return {str(k): strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [strict_json(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # numpy scalars and arrays
        return strict_json(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


def dumps(payload, **kwargs) -> str:
    return json.dumps(strict_json(payload), allow_nan=False, **kwargs)
