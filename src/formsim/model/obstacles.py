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
    """A ball of radius ``r`` around ``center`` that agents sense within ``R > r``; or,
    with a ``shape``, a convex core ``K`` (segment, box, polygon, polyhedron) around
    ``center``, rounded by ``r >= 0``.

    With a shape the distance ``δ = dist(x - center, K)`` takes the place of
    ``||x - O_k||`` everywhere: in eq. (14) (the paper's U with the clearance ``δ - r`` in
    place of ``||x - O_k|| - r``, a departure named in docs/equations.md §7), in the
    collision test ``δ <= r`` and in the clearance. A ball is the core ``{0}``.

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
    shape
        A :class:`~formsim.model.shapes.Shape` in coordinates relative to ``center``, or
        None (a ball). ``radius`` may then be 0.
    """

    __slots__ = (
        "center",
        "radius",
        "detection_radius",
        "velocity",
        "path",
        "shape",
        "shape_source",
    )

    def __init__(
        self,
        center,
        radius: float,
        detection_radius: float,
        *,
        velocity=None,
        path=None,
        shape=None,
        field: str = "obstacle",
    ):
        c = real_array(f"{field}.center", center, ndim=1)
        if c.size < 1:
            raise FormsimError(f"{field}.center", "must have at least one coordinate")
        bounded(f"{field}.center", c)
        if shape is not None:
            from .shapes import Shape

            if not isinstance(shape, Shape):
                raise FormsimError(
                    f"{field}.shape", f"expected a Shape, got {type(shape).__name__}"
                )
            if shape.dim != c.size:
                raise FormsimError(
                    f"{field}.shape", f"is {shape.dim}-D but the centre has {c.size} coordinates"
                )
            r = real_scalar(f"{field}.radius", radius)
            if not r >= 0:
                raise FormsimError(f"{field}.radius", f"({r!r}) must be >= 0 for a shape")
        else:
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
        self.shape = shape
        # the scenario table a shape was read from (to_dict writes it back), or None
        self.shape_source = None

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

    def offset(self, x: np.ndarray, t=None) -> np.ndarray:
        """``x_i - O_k(t) - p*``, shape ``(..., n, d)``, for positions ``(..., n, d)``: the
        vector from the core's closest point (the centre for a ball) to each agent.

        ``t``: None or a float (one time), or ``(T,)`` times for ``x`` ``(T, n, d)``; a
        still obstacle ignores it.
        """
        x = np.asarray(x, dtype=float)
        if t is None or not self.moving:
            rel = x - self.center
        else:
            c = self.center_at(t)
            rel = x - (c[:, None, :] if np.ndim(t) == 1 else c)
        if self.shape is not None:
            flat = rel.reshape(-1, self.dim)
            p, _ = self.shape.closest(flat)
            rel = (flat - p).reshape(rel.shape)
        return rel

    def clearance(self, x: np.ndarray, t=None) -> np.ndarray:
        """``δ_i - r``: ``||x_i - O|| - r`` for a ball, ``dist(x_i - O, K) - r`` for a shape,
        for positions ``(..., n, d)`` (at times ``t``, see :meth:`offset`); ``(..., n)``."""
        if self.shape is None and (t is None or not self.moving):
            return np.sqrt(((x - self.center) ** 2).sum(-1)) - self.radius
        rel = self.offset(x, t)
        return np.sqrt((rel * rel).sum(-1)) - self.radius

    def __eq__(self, other) -> bool:
        return (
            isinstance(other, Obstacle)
            and np.array_equal(self.center, other.center)
            and self.radius == other.radius
            and self.detection_radius == other.detection_radius
            and _same(self.velocity, other.velocity)
            and _same(self.path, other.path)
            and _same_shape(self.shape, other.shape)
        )

    __hash__ = None

    def __repr__(self) -> str:
        motion = ""
        if self.velocity is not None:
            motion = f", velocity={self.velocity.tolist()}"
        elif self.path is not None:
            motion = f", path={self.path.tolist()}"
        if self.shape is not None:
            motion += f", shape={self.shape.kind}({len(self.shape.vertices)} vertices)"
        return (
            f"Obstacle(center={self.center.tolist()}, radius={self.radius:g}, "
            f"detection_radius={self.detection_radius:g}{motion})"
        )


def _same(a, b) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


def _same_shape(a, b) -> bool:
    if a is None or b is None:
        return a is b
    return a.kind == b.kind and np.array_equal(a.vertices, b.vertices)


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

    def distances(self, x: np.ndarray, t=None) -> np.ndarray:
        """``δ_ik = ||x_i - O_k||`` (``dist(x_i - O_k, K_k)`` for a shape) for positions
        ``(..., n, d)`` (at times ``t``, :meth:`Obstacle.offset`); shape ``(..., n, m)``."""
        if t is None and not any(o.shape is not None for o in self.obstacles):
            diff = x[..., :, None, :] - self.centers
            return np.sqrt((diff**2).sum(-1))
        out = [np.sqrt((o.offset(x, t) ** 2).sum(-1)) for o in self.obstacles]
        return np.stack(out, axis=-1) if out else np.zeros(np.shape(x)[:-1] + (0,))

    def clearance(self, x: np.ndarray, t=None) -> np.ndarray:
        """``δ_ik - r_k``, shape ``(..., n, m)``."""
        return self.distances(x, t) - self.radius
