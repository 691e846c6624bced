"""Generated numba modules, kept as files so that numba's on-disk cache serves the next process.

A function made by ``exec`` has no file, so numba compiles it again in every process (3-6 s on two
cores for a closed-loop step). Code generated from a problem's expressions is written instead to a
file of the cache folder, named by a digest of its text and of whatever it calls that numba's cache
does not watch, and imported from there.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import sys
from pathlib import Path
from types import ModuleType

import platformdirs

from occtoolbox._version import __version__
from occtoolbox.core._io import write_atomic
from occtoolbox.errors import OutputExistsError, OutputPathError


def cache_dir() -> Path:
    """The user's cache folder of occtoolbox (not created here): ``$OCCTOOLBOX_CACHE/occtoolbox``
    if that variable is set, else the platform's user cache folder (:mod:`platformdirs`)."""
    base = os.environ.get("OCCTOOLBOX_CACHE")
    if base:
        return Path(base) / "occtoolbox"
    return Path(platformdirs.user_cache_dir("occtoolbox", appauthor=False))


def load_generated(prefix: str, text: str, watched: str = "") -> ModuleType | None:
    """The module whose source is ``text``, imported from ``cache_dir()/kernels``.

    The file is ``<prefix>_<digest>.py``, the digest of occtoolbox's version, ``text`` and
    ``watched`` (the source of what the module calls, which numba's cache does not track): a
    changed callee gives a new file, never stale machine code. Returns ``None`` where the folder
    cannot be written; the caller then compiles in-process.
    """
    digest = hashlib.sha256((__version__ + text + watched).encode()).hexdigest()[:20]
    module_name = f"{prefix}_{digest}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    path = cache_dir() / "kernels" / f"{module_name}.py"
    try:
        if not path.is_file():
            path.parent.mkdir(parents=True, exist_ok=True)
            write_atomic(path, text.encode())
    except OutputExistsError:
        pass  # another process wrote the same file first
    except (OSError, OutputPathError):
        return None
    spec = importlib.util.spec_from_file_location(module_name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module
    spec.loader.exec_module(module)
    return module
