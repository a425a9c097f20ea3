"""One line when a run compiles the numba kernels (a first run), none when it loads them.

A first compiled run spends seconds compiling before its first step; nothing else says
why it is silent. :func:`compile_notice` is a context manager: while it is active in a
thread, the first time numba *compiles* (not loads) a cached dispatcher in that thread,
it says :data:`MESSAGE` once, through ``say`` (the CLI writes it to stderr) or, by
default, as a :class:`CompileNotice` warning.

Detection: numba (0.68, ``Dispatcher.compile``) looks a signature up in its in-memory
overloads, then in the on-disk cache, and only when both miss fires the
``"numba:compile"`` event (:mod:`numba.core.event`) around the compilation. A listener
on that event therefore never hears a cache load. Dispatchers without a cache
(``cache=False``, a ``cfunc``) are ignored: they compile in every process, and the line
promises that later runs load from the cache.

Why a warning from the Python API: a Jupyter cell shows warnings on stderr by default,
once per place, while ``logging`` below WARNING is hidden unless configured, and the
``progress`` callback takes a float (a string would break callbacks written for it).
``warnings.filterwarnings("ignore", category=CompileNotice)`` silences it.
"""

from __future__ import annotations

import sys
import threading
import warnings
from collections.abc import Callable
from contextlib import contextmanager

__all__ = ["COMPILE_SECONDS", "MESSAGE", "CompileNotice", "compile_notice"]

#: About how long a first ``formsim run paper-b`` compiles (s), measured on this project's
#: 2-core development machine under load (see docs/performance.md, "Cold start").
COMPILE_SECONDS = 35

MESSAGE = (
    f"formsim: compiling the numba kernels once (about {COMPILE_SECONDS} s; "
    "later runs load them from the cache)"
)


class CompileNotice(UserWarning):
    """formsim is compiling its numba kernels (a first run in an empty numba cache)."""


_local = threading.local()
_registered = False
_register_lock = threading.Lock()


def _warn(message: str) -> None:
    warnings.warn(message, CompileNotice, stacklevel=2)


def _on_compile(dispatcher) -> None:
    say = getattr(_local, "say", None)
    if say is None or _local.said:
        return
    from numba.core.caching import NullCache

    cache = getattr(dispatcher, "_cache", None)
    if cache is None or isinstance(cache, NullCache):
        return
    _local.said = True
    try:
        say(MESSAGE)
    except Exception:  # noqa: BLE001 - a notice (a warning made an error) must not
        pass  # abort numba's compilation, which calls this listener


def register() -> None:
    """Listen to numba's compile events (once per process; no cost without a notice)."""
    global _registered
    with _register_lock:
        if _registered:
            return
        from numba.core import event

        class _Listener(event.Listener):
            def on_start(self, ev):
                _on_compile(ev.data.get("dispatcher"))

            def on_end(self, ev):
                pass

        event.register("numba:compile", _Listener())
        _registered = True


@contextmanager
def compile_notice(say: Callable[[str], None] | None = None):
    """Say :data:`MESSAGE` once if numba compiles a cached kernel in this thread meanwhile.

    ``say(message)`` (default: a :class:`CompileNotice` warning) is called from the
    compiling thread, before the compilation. Nested uses are one: the outermost's
    ``say`` speaks, at most once.
    """
    if getattr(_local, "say", None) is not None:
        yield
        return
    if "numba" in sys.modules:  # else the first compiled module registers it (_cache.stamp)
        register()
    _local.say, _local.said = say or _warn, False
    try:
        yield
    finally:
        _local.say = None
