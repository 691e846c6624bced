"""Where numba keeps the machine code of occtoolbox's kernels: the user's cache folder, not the
installed package.

By default numba writes each cached kernel's ``*.nbi`` and ``*.nbc`` files into ``__pycache__``
beside its source. pip does not know those files, so uninstalling occtoolbox (as ``pip install -e
.`` does over a regular ``pip install .``) leaves ``site-packages/occtoolbox`` behind, holding
nothing but them. With no ``__init__.py`` left, Python then imports that folder as an empty
namespace package instead of the editable checkout, from any folder but the checkout itself:
``occtoolbox.__version__`` is missing and ``occtoolbox.core._io`` is not found.

Importing this module (``occtoolbox/__init__.py`` does, before any kernel module: numba picks a
kernel's cache folder as the kernel is decorated) calls :func:`install`. It puts a cache locator
ahead of numba's own that keeps the kernels of this package's files (and of
``occtoolbox.solvers``) in :func:`kernel_folder`, one folder per source folder, as numba's
``NUMBA_CACHE_DIR`` would. Where ``NUMBA_CACHE_DIR`` is set, numba's own choice stands; where the
folder cannot be written, numba falls back to its usual places. Machine code is still
checked against its source file's time stamp and size, so a reinstall recompiles.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import platformdirs
from numba.core import caching, config

# recent numba releases name these without the leading underscore, older ones with it
_USER_PROVIDED = getattr(caching, "UserProvidedCacheLocator",
                         getattr(caching, "_UserProvidedCacheLocator", None))
_CACHE_IMPL = getattr(caching, "CacheImpl", getattr(caching, "_CacheImpl", None))


def kernel_folder() -> Path:
    """``numba/`` in the platform's user cache folder of occtoolbox (:mod:`platformdirs`).

    Not under ``$OCCTOOLBOX_CACHE``: that variable moves the solved controllers and the generated
    modules, and the processes that set it (tests, studies' workers) would otherwise compile every
    kernel again; ``NUMBA_CACHE_DIR`` moves the kernels."""
    return Path(platformdirs.user_cache_dir("occtoolbox", appauthor=False)) / "numba"


def package_roots() -> tuple[Path, ...]:
    """The folders whose sources' kernels this locator serves: ``occtoolbox/``, and the folder
    ``occtoolbox.solvers`` is installed from (``solvers/`` of the checkout in an editable install)."""
    roots = [Path(__file__).resolve().parents[1]]
    spec = importlib.util.find_spec("occtoolbox.solvers")
    if spec is not None and spec.submodule_search_locations:
        roots += [Path(p).resolve() for p in spec.submodule_search_locations]
    return tuple(dict.fromkeys(roots))


def _inside(py_file: str, roots: tuple[Path, ...]) -> bool:
    path = Path(py_file).resolve()
    return any(path.is_relative_to(root) for root in roots)


if _USER_PROVIDED is not None:

    class PackageCacheLocator(_USER_PROVIDED):
        """numba's ``NUMBA_CACHE_DIR`` locator, with :func:`kernel_folder` for the folder, for the
        kernels of occtoolbox's own files only."""

        roots: tuple[Path, ...] = ()

        def __init__(self, py_func, py_file):
            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            self._cache_path = str(kernel_folder() / self.get_suitable_cache_subpath(py_file))

        @classmethod
        def from_function(cls, py_func, py_file):
            if config.CACHE_DIR or not _inside(py_file, cls.roots):
                return None  # NUMBA_CACHE_DIR, or another package's function: numba decides
            # skip UserProvidedCacheLocator's own test of NUMBA_CACHE_DIR; the source-file mixin
            # returns None where the folder cannot be made or written
            return super(_USER_PROVIDED, cls).from_function(py_func, py_file)


def install() -> bool:
    """Put :class:`PackageCacheLocator` first among numba's locators (once); False where this
    numba has no such extension point, and its default places stand."""
    locators = getattr(_CACHE_IMPL, "_locator_classes", None)
    if _USER_PROVIDED is None or not isinstance(locators, list):
        return False
    if PackageCacheLocator not in locators:
        PackageCacheLocator.roots = package_roots()
        locators.insert(0, PackageCacheLocator)
    return True


install()
