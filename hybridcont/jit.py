"""Where numba keeps hybridcont's compiled kernels: one cache per user, keyed by content.

numba's default cache sits in the ``__pycache__`` folder next to each source file, so every
fresh clone or reinstall of hybridcont compiles all its kernels again (tens of seconds for the
simulator's).  :class:`PackageCacheLocator` keeps them instead in a per-user folder,

    $HYBRIDCONT_CACHE_DIR, else $XDG_CACHE_HOME/hybridcont, else ~/.cache/hybridcont
    (then numba-<numba version>/<kernel digest>/<module path inside the package>/)

named by the module's path *inside the package* (not on disk) under the hash of every kernel
module of the package (each file that uses ``njit``; numba does not see a change in a kernel
called from another file, so any change to any kernel file recompiles them all), which is
also the entries' stamp.  A fresh install of the same version therefore finds the kernels
compiled by an earlier one; another version (or a working tree with edited kernels) compiles
its own into its own folder, so two versions in use side by side do not evict each other
(about 10 MB per version; delete the folder to reclaim it).  numba still keys each entry by
signature and CPU.  Functions outside hybridcont, and a cache folder that cannot be written,
fall back to numba's own locators.

:func:`install` switches it on through numba's ``NUMBA_CACHE_LOCATOR_CLASSES`` setting without
importing numba (hybridcont/__init__ calls it; a value the user set is left alone).
``HYBRIDCONT_CACHE_DIR`` pointing at an empty folder gives a cold start (the benchmarks use it).
"""
from __future__ import annotations

import functools
import hashlib
import os
import sys
from pathlib import Path

__all__ = ["install", "cache_dir", "PackageCacheLocator"]

_PACKAGE = Path(__file__).resolve().parent
#: numba's own locators, tried after ours (names in numba.core.caching)
_NUMBA_DEFAULT = ("UserProvidedCacheLocator", "InTreeCacheLocator", "UserWideCacheLocator",
                  "IPythonCacheLocator", "ZipCacheLocator")


def cache_dir() -> Path:
    """The folder hybridcont's compiled kernels are cached in (see the module docstring)."""
    env = os.environ.get("HYBRIDCONT_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "hybridcont"


@functools.lru_cache(maxsize=None)
def _kernel_digest() -> str:
    """sha256 over the package's kernel modules (the .py files that mention ``njit``), in path order."""
    h = hashlib.sha256()
    for p in sorted(_PACKAGE.rglob("*.py")):
        data = p.read_bytes()
        if b"njit" in data:
            h.update(p.relative_to(_PACKAGE).as_posix().encode())
            h.update(hashlib.sha256(data).digest())
    return h.hexdigest()


def _locator_class():
    from numba.core import caching

    class _Locator(caching._SourceFileBackedLocatorMixin, caching._CacheLocator):
        """numba cache locator for hybridcont's kernels (see :mod:`hybridcont.jit`)."""

        def __init__(self, py_func, py_file):
            import numba

            self._py_file = py_file
            self._lineno = py_func.__code__.co_firstlineno
            rel = Path(py_file).resolve().parent.relative_to(_PACKAGE)
            self._cache_path = str(cache_dir() / f"numba-{numba.__version__}" / _kernel_digest()[:16] / rel.as_posix())

        def get_cache_path(self):
            return self._cache_path

        def get_source_stamp(self):
            return ("hybridcont", _kernel_digest())

        @classmethod
        def from_function(cls, py_func, py_file):
            try:
                Path(py_file).resolve().relative_to(_PACKAGE)
            except ValueError:
                return None  # not hybridcont's: numba's own locators
            return super().from_function(py_func, py_file)  # None if the folder is not writable

    _Locator.__name__ = _Locator.__qualname__ = "PackageCacheLocator"
    return _Locator


def __getattr__(name):  # PackageCacheLocator is built on first use (it needs numba)
    if name == "PackageCacheLocator":
        cls = _locator_class()
        globals()[name] = cls
        return cls
    raise AttributeError(name)


def install() -> None:
    """Use :class:`PackageCacheLocator` first, then numba's own locators, for every function
    compiled with ``cache=True`` from now on.  Does not import numba; does nothing if the user
    chose locators (``NUMBA_CACHE_LOCATOR_CLASSES``) or if numba is too old to take them."""
    if os.environ.get("NUMBA_CACHE_LOCATOR_CLASSES"):
        return
    value = ",".join((f"{__name__}.PackageCacheLocator",) + _NUMBA_DEFAULT)
    os.environ["NUMBA_CACHE_LOCATOR_CLASSES"] = value
    config = sys.modules.get("numba.core.config")
    if config is not None and hasattr(config, "CACHE_LOCATOR_CLASSES") and not config.CACHE_LOCATOR_CLASSES:
        config.CACHE_LOCATOR_CLASSES = value  # numba already imported: its settings were read
