"""Spherical obstacles with a detection radius (Wang & Li 2020, eq. 13), still or moving.

A moving obstacle (docs/equations.md §11.7) has a ``velocity`` (its centre moves as
``O_k(t) = O_k + velocity t``) or a ``path`` of timed waypoints ``[[t, x, y(, z)], ...]``
(piecewise linear in t, held still before its first and past its last waypoint). Both are
stored as knots (:meth:`Obstacle.knots`) that the compiled engine reads.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..checks import bounded, real_array, real_scalar
from ..errors import FormsimError

__all__ = ["Obstacle", "ObstacleField"]


class Obstacle:
    """A ball of radius ``r`` around ``center`` that agents sense within ``R > r``.

    Parameters
    ----------
    center
        ``(d,)`` centre ``O_k``, in metres.
    radius
        ``r_k > 0``: an agent at ``||x_i - O_k|| <= r_k`` has collided.
    detection_radius
        ``R_k > r_k``: the avoidance law acts only within this distance.
    velocity
        ``(d,)`` m/s, or None: the centre moves as ``center + velocity t``.
    path
        ``(K, 1 + d)`` waypoints ``[t, x, y(, z)]`` with strictly increasing ``t``, or None:
        the centre follows them piecewise linearly and is held past the ends; ``center``
        is then the first waypoint's position. Excludes ``velocity``.
    """

    __slots__ = ("center", "radius", "detection_radius", "velocity", "path")

    def __init__(
        self,
        center,
        radius: float,
        detection_radius: float,
        *,
        velocity=None,
        path=None,
        field: str = "obstacle",
    ):
        c = real_array(f"{field}.center", center, ndim=1)
        if c.size < 1:
            raise FormsimError(f"{field}.center", "must have at least one coordinate")
        bounded(f"{field}.center", c)
        r = real_scalar(f"{field}.radius", radius, positive=True)
        big_r = real_scalar(f"{field}.detection_radius", detection_radius, positive=True)
        bounded(f"{field}.detection_radius", np.array(big_r))
        if not big_r > r:
            raise FormsimError(
                f"{field}.detection_radius", f"({big_r!r}) must exceed radius ({r!r})"
            )
        vel = pth = None
        if velocity is not None and path is not None:
            raise FormsimError(f"{field}.path", "give either velocity or path, not both")
        if velocity is not None:
            vel = real_array(f"{field}.velocity", velocity, ndim=1)
            bounded(f"{field}.velocity", vel)
            if vel.size != c.size:
                raise FormsimError(
                    f"{field}.velocity", f"has {vel.size} coordinates, the centre {c.size}"
                )
            vel.setflags(write=False)
        if path is not None:
            pth = real_array(f"{field}.path", path, ndim=2)
            bounded(f"{field}.path", pth)
            if pth.shape[0] < 1 or pth.shape[1] != 1 + c.size:
                raise FormsimError(
                    f"{field}.path",
                    f"must be a list of [t, {', '.join('xyz'[: c.size])}] waypoints "
                    f"(got shape {list(pth.shape)})",
                )
            if np.any(np.diff(pth[:, 0]) <= 0):
                raise FormsimError(f"{field}.path", "waypoint times must strictly increase")
            if pth[0, 0] < 0:
                raise FormsimError(f"{field}.path", f"starts at t = {pth[0, 0]:g}; use t >= 0")
            pth.setflags(write=False)
        c.setflags(write=False)
        self.center, self.radius, self.detection_radius = c, r, big_r
        self.velocity, self.path = vel, pth

    @property
    def moving(self) -> bool:
        """Whether the centre moves (a zero velocity, or a path that stays put, does not)."""
        if self.velocity is not None:
            return bool(np.any(self.velocity != 0))
        if self.path is not None:
            return bool(np.any(self.path[:, 1:] != self.path[0, 1:]))
        return False

    def knots(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(times (K,), points (K, d), tail (d,))``: the centre is the piecewise-linear
        interpolant of the knots, held before the first, and ``points[-1] + tail (t -
        times[-1])`` after the last (``tail`` is the velocity, or 0 for a path)."""
        d = self.dim
        if self.path is not None:
            return self.path[:, 0].copy(), self.path[:, 1:].copy(), np.zeros(d)
        tail = np.zeros(d) if self.velocity is None else self.velocity.copy()
        return np.zeros(1), self.center.reshape(1, d).copy(), tail

    def center_at(self, t) -> np.ndarray:
        """``O_k(t)``: ``(d,)`` for a scalar ``t``, ``(T, d)`` for times ``(T,)``."""
        tt = np.asarray(t, dtype=float)
        times, pts, tail = self.knots()
        flat = np.atleast_1d(tt)
        out = np.empty((flat.size, self.dim))
        for k in range(self.dim):
            out[:, k] = np.interp(flat, times, pts[:, k])
        past = flat > times[-1]
        if past.any() and np.any(tail != 0):
            out[past] += (flat[past] - times[-1])[:, None] * tail
        return out[0] if tt.ndim == 0 else out

    def velocity_at(self, t: float) -> np.ndarray:
        """``dO_k/dt`` at ``t`` (right-continuous at waypoints), ``(d,)``."""
        times, pts, tail = self.knots()
        if t >= times[-1]:
            return tail.copy()
        if t < times[0]:
            return np.zeros(self.dim)
        k = int(np.searchsorted(times, t, side="right")) - 1
        return (pts[k + 1] - pts[k]) / (times[k + 1] - times[k])

    @property
    def dim(self) -> int:
        return self.center.size

    def clearance(self, x: np.ndarray) -> np.ndarray:
        """``||x_i - O|| - r`` for positions ``(..., n, d)``; shape ``(..., n)``."""
        return np.sqrt(((x - self.center) ** 2).sum(-1)) - self.radius

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, Obstacle)
            and np.array_equal(self.center, other.center)
            and self.radius == other.radius
            and self.detection_radius == other.detection_radius
            and _same(self.velocity, other.velocity)
            and _same(self.path, other.path)
        )

    __hash__ = None

    def __repr__(self) -> str:
        motion = ""
        if self.velocity is not None:
            motion = f", velocity={self.velocity.tolist()}"
        elif self.path is not None:
            motion = f", path={self.path.tolist()}"
        return (
            f"Obstacle(center={self.center.tolist()}, radius={self.radius:g}, "
            f"detection_radius={self.detection_radius:g}{motion})"
        )


def _same(a, b) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


class ObstacleField:
    """Obstacles stacked into arrays for vectorised evaluation.

    Attributes
    ----------
    centers : ndarray, shape (m, d)
    radius, detection_radius : ndarray, shape (m,)
    """

    __slots__ = ("obstacles", "centers", "radius", "detection_radius")

    def __init__(self, obstacles: Sequence[Obstacle], dim: int):
        self.obstacles = tuple(obstacles)
        for k, ob in enumerate(self.obstacles):
            if ob.dim != dim:
                raise FormsimError(
                    f"obstacles[{k}].center",
                    f"has {ob.dim} coordinates but agents live in {dim}-D",
                )
        m = len(self.obstacles)
        self.centers = np.array([o.center for o in self.obstacles]).reshape(m, dim)
        self.radius = np.array([o.radius for o in self.obstacles])
        self.detection_radius = np.array([o.detection_radius for o in self.obstacles])

    def __len__(self) -> int:
        return len(self.obstacles)

    def distances(self, x: np.ndarray) -> np.ndarray:
        """``δ_ik = ||x_i - O_k||`` for positions ``(..., n, d)``; shape ``(..., n, m)``."""
        diff = x[..., :, None, :] - self.centers
        return np.sqrt((diff**2).sum(-1))

    def clearance(self, x: np.ndarray) -> np.ndarray:
        """``δ_ik - r_k``, shape ``(..., n, m)``."""
        return self.distances(x) - self.radius
