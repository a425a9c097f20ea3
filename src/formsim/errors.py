"""Exceptions and warnings raised by formsim.

Every error that bad input can cause is a :class:`FormsimError`, a subclass of
``ValueError`` (:class:`FormsimTypeError`, for an argument of the wrong type, is also a
``TypeError``). Its message names the offending field and how to fix it, e.g.
``obstacles[1].detection_radius (2.0) must exceed radius (2.5)``.
"""

from __future__ import annotations

__all__ = ["FormsimError", "FormsimTypeError", "ScenarioError", "FormsimWarning"]


class FormsimError(ValueError):
    """Invalid input to a formsim constructor or function.

    Parameters
    ----------
    field
        Dotted path of the offending field (``"graph.adjacency"``), or ``""``.
    message
        What is wrong and how to fix it.
    """

    def __init__(self, field: str, message: str):
        self.field = field
        self.reason = message
        sep = " " if message.startswith("(") else ": "
        super().__init__(f"{field}{sep}{message}" if field else message)

    def with_prefix(self, prefix: str) -> FormsimError:
        """Return a copy whose field path starts with ``prefix``."""
        field = f"{prefix}.{self.field}" if self.field else prefix
        if self.field.startswith("["):
            field = f"{prefix}{self.field}"
        return type(self)(field, self.reason)


class FormsimTypeError(FormsimError, TypeError):
    """An argument of the wrong type (a list for a mapping, a number for a callable).

    Both a :class:`FormsimError` and a ``TypeError``, so either ``except`` catches it.
    """


class ScenarioError(FormsimError):
    """Invalid scenario file or scenario data.

    ``source`` is the file the error came from (or ``""``); it prefixes the
    message, as in ``scenario.toml: time.dt (-1) must be positive``.
    """

    def __init__(self, field: str, message: str, source: str = ""):
        self.source = source
        super().__init__(field, message)
        if source:
            self.args = (f"{source}: {self.args[0]}",)


class FormsimWarning(UserWarning):
    """A legal but suspicious input (a graph without a directed spanning tree, say)."""
