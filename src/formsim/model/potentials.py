"""Scalar potentials of squared distance, each with its derivative.

Forces are derived from these in one place, :mod:`formsim.protocols.paper`:
for a pair potential ``φ(s)``, ``s = ||x_i - x_j||^2``, the gradient is
``∇_{x_i} φ = 2 φ'(s) (x_i - x_j)``.

All functions broadcast over NumPy arrays.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable

import numpy as np

__all__ = [
    "Kernel",
    "LogInverseSquare",
    "LogInverse",
    "UserKernel",
    "KERNELS",
    "KERNEL_CODES",
    "get_kernel",
    "velocity_adjust",
    "obstacle_potential",
    "obstacle_potential_ds",
]


class Kernel(ABC):
    """A formation kernel ``φ(s, h)``: the formation potential is ``Θ = a φ``.

    ``s`` is the squared distance ``||x_i - x_j||^2`` and ``h`` the desired
    distance ``h_ij``. Definition 1 of Wang & Li 2020 asks ``φ >= 0``, ``φ -> inf``
    as ``s -> 0`` and ``s -> inf``, and ``φ = 0`` at ``s = h^2``.
    """

    name: str

    @abstractmethod
    def value(self, s, h):
        """``φ(s, h)``."""

    @abstractmethod
    def ds(self, s, h):
        """``∂φ/∂s (s, h)``."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class LogInverseSquare(Kernel):
    """``φ = ln(s/h^2) + h^2/s - 1`` (default; docs/equations.md §4, the reading of eq. 9).

    The log-barrier of Tanner, Jadbabaie & Pappas, shifted to vanish at ``h``.
    ``∂φ/∂s = (s - h^2) / s^2``.
    """

    name = "log-inverse-square"

    def value(self, s, h):
        h2 = h * h
        return np.log(s / h2) + h2 / s - 1.0

    def ds(self, s, h):
        return (s - h * h) / (s * s)


class LogInverse(Kernel):
    """``φ = ln(r/h) + h/r - 1`` with ``r = sqrt(s)``: the alternative reading of eq. (9).

    ``∂φ/∂s = (1 - h/r) / (2 s)``.
    """

    name = "log-inverse"

    def value(self, s, h):
        r = np.sqrt(s)
        return np.log(r / h) + h / r - 1.0

    def ds(self, s, h):
        return (1.0 - h / np.sqrt(s)) / (2.0 * s)


class UserKernel(Kernel):
    """A kernel from two vectorised callables ``value(s, h)`` and ``ds(s, h)``.

    Parameters
    ----------
    value, ds
        ``φ`` and ``∂φ/∂s``, both taking squared distance ``s`` and desired
        distance ``h`` (NumPy arrays of equal shape) and returning arrays.
    name
        Label used in results and files.
    """

    def __init__(self, value: Callable, ds: Callable, name: str = "user"):
        from ..errors import FormsimTypeError

        for label, fn in (("value", value), ("ds", ds)):
            if not callable(fn):
                raise FormsimTypeError(
                    f"UserKernel.{label}",
                    f"UserKernel needs two callables, value(s, h) and ds(s, h); "
                    f"{label} is not callable (got {type(fn).__name__})",
                )
        if not isinstance(name, str):
            raise FormsimTypeError(
                "UserKernel.name", f"expected a string, got {type(name).__name__}"
            )
        self._value, self._ds, self.name = value, ds, name

    def value(self, s, h):
        return self._value(s, h)

    def ds(self, s, h):
        return self._ds(s, h)

    def __repr__(self) -> str:
        return f"UserKernel(name={self.name!r})"


KERNELS: dict[str, type[Kernel]] = {
    LogInverseSquare.name: LogInverseSquare,
    LogInverse.name: LogInverse,
}

#: The integer code of each named kernel in the compiled backends (:mod:`formsim.backends`),
#: the one table both read. Each backend branches on these numbers in its own file and
#: checks them against this table when it is imported (numba's cache would not notice an
#: edit here).
KERNEL_CODES: dict[str, int] = {LogInverseSquare.name: 0, LogInverse.name: 1}


def get_kernel(kernel) -> Kernel:
    """A :class:`Kernel` from a name in :data:`KERNELS` or a kernel instance."""
    from ..errors import FormsimError

    if isinstance(kernel, Kernel):
        return kernel
    if isinstance(kernel, str) and kernel in KERNELS:
        return KERNELS[kernel]()
    raise FormsimError(
        "protocol.kernel", f"unknown kernel {kernel!r}; choose one of {sorted(KERNELS)}"
    )


def velocity_adjust(e, beta: float):
    """Velocity adjust function ``Ψ(e) = β e / (1 + ||e||^2)`` (Wang & Li 2020, eq. 12).

    ``e`` has shape ``(..., d)``; the norm is over the last axis. ``||Ψ||`` peaks
    at ``β/2`` for ``||e|| = 1``.
    """
    return beta * e / (1.0 + (e * e).sum(-1, keepdims=True))


def obstacle_potential(q, r, big_r, gamma: float):
    """``U(δ) = γ((R^2 - r^2)/(δ^2 - r^2) - 1)^2`` inside ``r < δ <= R``, else 0 (eq. 13).

    ``q = δ^2``. For ``q <= r^2`` (a collision) the potential is undefined and
    ``inf`` is returned.
    """
    q, r, big_r = np.broadcast_arrays(q, r, big_r)
    r2, big_r2 = r * r, big_r * big_r
    with np.errstate(divide="ignore", invalid="ignore"):
        inner = gamma * ((big_r2 - r2) / (q - r2) - 1.0) ** 2
    return np.where(q > big_r2, 0.0, np.where(q > r2, inner, np.inf))


def obstacle_potential_ds(q, r, big_r, gamma: float):
    """``∂U/∂(δ^2) = -2γ (R^2 - r^2)(R^2 - δ^2) / (δ^2 - r^2)^3`` for ``δ <= R``, else 0.

    Its gradient ``∇_{x_i} U = 2 ∂U/∂(δ^2) (x_i - O)`` is eq. (14). For ``δ <= r``
    the law is undefined; the same rational expression is returned (infinite at
    ``δ = r``) so that a trial Runge-Kutta stage stays finite. Any accepted state
    with ``δ <= r`` ends the run as a collision event, so this branch never reaches
    a stored result.
    """
    r2, big_r2 = r * r, big_r * big_r
    with np.errstate(divide="ignore", invalid="ignore"):
        val = -2.0 * gamma * (big_r2 - r2) * (big_r2 - q) / (q - r2) ** 3
    return np.where(q > big_r2, 0.0, val)
