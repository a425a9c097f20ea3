"""Spherical obstacles with a detection radius (Wang & Li 2020, eq. 13)."""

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
    """

    __slots__ = ("center", "radius", "detection_radius")

    def __init__(self, center, radius: float, detection_radius: float, *, field: str = "obstacle"):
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
        c.setflags(write=False)
        self.center, self.radius, self.detection_radius = c, r, big_r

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
        )

    __hash__ = None

    def __repr__(self) -> str:
        return (
            f"Obstacle(center={self.center.tolist()}, radius={self.radius:g}, "
            f"detection_radius={self.detection_radius:g})"
        )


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
