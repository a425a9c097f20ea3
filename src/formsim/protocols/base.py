"""Base classes for control laws: a protocol is a sum of terms."""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class Term(ABC):
    """One additive part of a control law, ``u_i^term(x, v)``.

    ``__call__`` takes positions and velocities of shape ``(..., n, d)`` and the
    time ``t`` (a float, or an array of shape ``(...)``), and returns the control
    contribution of shape ``(..., n, d)``. Only time-varying terms use ``t``. Terms that derive from
    a potential also give ``potential(x)`` with shape ``(...)``.
    """

    name: str

    @abstractmethod
    def __call__(self, x: np.ndarray, v: np.ndarray, t=0.0) -> np.ndarray: ...

    def potential(self, x: np.ndarray) -> np.ndarray | None:
        """Scalar potential whose negative gradient this term is, or ``None``."""
        return None


class Protocol(ABC):
    """A control law ``u = sum of terms``, mapping states to inputs.

    Subclasses set ``terms``, a tuple of :class:`Term`. All methods broadcast
    over leading batch/time axes: ``x`` and ``v`` have shape ``(..., n, d)``.
    """

    name: str
    terms: tuple[Term, ...]

    def control_terms(self, x: np.ndarray, v: np.ndarray, t=0.0) -> dict[str, np.ndarray]:
        """Each term's contribution, ``{name: (..., n, d)}``."""
        return {term.name: term(x, v, t) for term in self.terms}

    def control(self, x: np.ndarray, v: np.ndarray, t=0.0) -> np.ndarray:
        """The total input ``u``, shape ``(..., n, d)``."""
        u = self.terms[0](x, v, t)
        for term in self.terms[1:]:
            u = u + term(x, v, t)
        return u

    @abstractmethod
    def lyapunov(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The protocol's energy/Lyapunov candidate, shape ``(...)``."""


class SumProtocol(Protocol):
    """A protocol that is a plain sum of terms, with the paper's V (eq. 17) as its energy.

    Used for the rival protocols so that every protocol is measured by the same ``V``.

    Parameters
    ----------
    name
        The protocol's name.
    terms
        Its terms.
    energy
        A :class:`PaperProtocol` whose ``lyapunov`` gives ``V``.
    """

    def __init__(self, name: str, terms, energy: Protocol):
        self.name, self.terms, self._energy = name, tuple(terms), energy

    def lyapunov(self, x, v):
        return self._energy.lyapunov(x, v)
