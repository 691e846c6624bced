r"""The user's controller cache: solved segment controllers keyed by problem hash and version.

Entries live in one folder: ``$OCCTOOLBOX_CACHE`` if set, else the platform's user cache folder from
:mod:`platformdirs` (``$XDG_CACHE_HOME/occtoolbox`` or ``~/.cache/occtoolbox`` on Linux,
``~/Library/Caches/occtoolbox`` on macOS, ``%LOCALAPPDATA%\occtoolbox\Cache`` on Windows).
Their names are derived from a sanitized problem name and the hash, and are
always inside that folder, whatever the problem calls itself. An entry that fails any check of
:meth:`SegmentController.load` is solved again, never crashed on.
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

from occtoolbox._version import __version__
from occtoolbox.core._io import is_own_file
from occtoolbox.core.generated import cache_dir
from occtoolbox.definition.problem import SegmentProblem
from occtoolbox.errors import ControllerFileError, OutputPathError, UnusableResultError
from occtoolbox.solving.segment import SegmentController, solve_segment, unusable_reasons

_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")


def cache_path(problem: SegmentProblem) -> Path:
    """Where the controller of ``problem`` is cached: ``<name>-<hash16>-v<version>.npz``."""
    folder = cache_dir()
    safe = _UNSAFE.sub("_", problem.name).strip("_-")[:48] or "problem"
    path = folder / f"{safe}-{problem.hash[:16]}-v{__version__}.npz"
    if path.resolve().parent != folder.resolve():  # pragma: no cover - guaranteed by the pattern
        raise OutputPathError(f"cache entry {path} would leave the cache folder {folder}")
    return path


def cached_controller(problem: SegmentProblem, progress: bool = False
                      ) -> tuple[SegmentController, bool, Path]:
    """The controller of ``problem`` from the cache, or solved and cached.

    Returns the controller, whether it came from the cache, and the cache file.

    Raises
    ------
    UnusableResultError
        If the solve did not converge or gave an unusable controller (nothing is cached then).
    """
    path = cache_path(problem)
    if path.is_file():
        try:
            return SegmentController.load(path, problem=problem), True, path
        except ControllerFileError as exc:
            print(f"note: cached controller unusable ({exc}); solving again", file=sys.stderr)
    controller, hjb, bk = solve_segment(problem, progress=progress)
    reasons = unusable_reasons(controller, hjb, bk)
    if reasons:
        raise UnusableResultError(f"solving {problem.source or problem.name} gave an unusable "
                                  f"controller: {'; '.join(reasons)}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() and not is_own_file(path):
            path.unlink()  # a damaged entry: the cache's by its name, not a user's file
        controller.save(path, overwrite=True)
    except OSError as exc:  # a read-only or full cache costs the next run a solve, not this one
        why = getattr(exc, "strerror", None) or str(exc)
        print(f"note: could not cache the controller in {path.parent} ({why}); it is used "
              "uncached. Set OCCTOOLBOX_CACHE to a writable folder to keep it", file=sys.stderr)
    return controller, False, path
