"""The ``formsim`` command.

Exit codes: 0 ok; 1 a run ended on an event (collision or divergence), after its
outputs were written; 2 bad input (one line on stderr, no traceback); 3 an
internal error (one line; set ``FORMSIM_DEBUG=1`` for the traceback).

Layout: :mod:`.root` holds the group, which loads each command's module (``run.py``,
``list_cmd.py``, ``show.py``, ``validate.py``, ``reproduce.py``, ``compare.py``,
``bench.py``, ``sweep.py``, ``tune.py``) only when that command is asked for, and
:func:`main`, which maps errors to exit codes. What the commands share (``--set``,
``--out``, ``--no-plots``, ``KEY=VALUE`` parsing, the progress bar, the exit codes)
is defined once, in :mod:`.options`.
"""

from __future__ import annotations

from .options import EXIT_EVENT, EXIT_INPUT, EXIT_INTERNAL, EXIT_INTERRUPTED, EXIT_OK
from .root import cli, main

__all__ = [
    "cli",
    "main",
    "EXIT_OK",
    "EXIT_EVENT",
    "EXIT_INPUT",
    "EXIT_INTERNAL",
    "EXIT_INTERRUPTED",
]
