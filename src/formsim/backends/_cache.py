"""numba's cache, keyed on every source file the compiled code is built from.

numba stamps a cached function with a hash of its own source file only. A compiled
function that calls one from another file holds that code inlined, and globals it reads
(the Runge-Kutta tableau of :mod:`formsim.integrate.rk`, the event probes of
:mod:`formsim.integrate.driver`) are frozen in as constants: an edit there would go
unnoticed and a stale kernel would run. :func:`stamp` adds the hash of every file in
:data:`SOURCES` to the stamp of each cached dispatcher of a module, so that any edit to
any of them recompiles everything, and compiled code may call across the files of
``backends/`` freely.

This reaches into numba's cache object (``Dispatcher._cache._cache_file._source_stamp``,
numba 0.68). Should a numba release move it, :func:`stamp` raises at import, and
``tests/test_backend_dense.py`` checks that every cached dispatcher carries the stamp.
"""

from __future__ import annotations

import hashlib
from functools import cache
from pathlib import Path

__all__ = ["SOURCES", "sources_stamp", "stamp"]

_PACKAGE = Path(__file__).resolve().parent.parent

#: Folders (every ``*.py`` in them) and files, relative to the ``formsim`` package, whose
#: code or constants reach compiled kernels (model/shapes.py: the ShapePack the kernels
#: build, backends/shapes.params_pack).
SOURCES = ("backends", "integrate", "model/potentials.py", "model/shapes.py")
#: Files in those folders that no kernel compiles: the JAX engine (an edit there must
#: not make every process recompile the numba kernels).
NOT_COMPILED = ("jax_engine.py", "jax_solve.py", "jax_rivals.py")


@cache
def sources_stamp() -> str:
    """SHA-256 over the paths and contents of every file in :data:`SOURCES`, hex."""
    digest = hashlib.sha256()
    for entry in SOURCES:
        path = _PACKAGE / entry
        files = sorted(path.glob("*.py")) if path.is_dir() else [path]
        for f in (f for f in files if f.name not in NOT_COMPILED):
            digest.update(f.relative_to(_PACKAGE).as_posix().encode())
            digest.update(f.read_bytes())
    return digest.hexdigest()


def stamp(namespace: dict) -> int:
    """Key the cache of every cached numba dispatcher in ``namespace`` (a module's
    ``globals()``, or a dict of dispatchers) on :func:`sources_stamp`; returns how many.

    Call it once, after the dispatchers are defined and before they first compile.
    """
    from numba.core.dispatcher import Dispatcher

    from .notice import register

    register()  # the first run's compile notice hears numba compile these (backends.notice)
    count = 0
    for obj in namespace.values():
        if not isinstance(obj, Dispatcher) or obj._cache is None:
            continue
        cache_file = getattr(obj._cache, "_cache_file", None)
        if cache_file is None:  # a NullCache: caching is off for this function
            continue
        own = cache_file._source_stamp
        if isinstance(own, tuple) and len(own) == 2 and own[1] == sources_stamp():
            continue  # stamped already
        cache_file._source_stamp = (own, sources_stamp())
        count += 1
    return count
