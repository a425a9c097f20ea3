"""Obstacle (model/obstacles.py): clearance and input checks."""

from __future__ import annotations

import numpy as np
import pytest

from formsim import FormsimError, Obstacle
from helpers import pin


def test_obstacle_clearance():
    ob = Obstacle([1.0, 2.0], 0.5, 1.5)
    x = np.array([[1.0, 2.0], [4.0, 6.0]])
    assert np.allclose(ob.clearance(x), [-0.5, 4.5])
    assert ob.dim == 2 and ob == Obstacle([1, 2], 0.5, 1.5)


@pytest.mark.parametrize(
    "args, match",
    [
        (
            ([0, 0], 2.0, 2.0),
            pin("obstacle.detection_radius", r"\(2(\.0)?\) must exceed radius \(2(\.0)?\)"),
        ),
        (
            ([0, 0], 2.0, 1.0),
            pin("obstacle.detection_radius", r"\(1(\.0)?\) must exceed radius \(2(\.0)?\)"),
        ),
        (([0, 0], -1.0, 1.0), pin("obstacle.radius", r"\(-1(\.0)?\) must be positive")),
        (([0, 0], 0.0, 1.0), pin("obstacle.radius", r"\(0(\.0)?\) must be positive")),
        (([0, np.inf], 1.0, 2.0), r"obstacle\.center: entry \[1\] is inf"),
        (([0, np.nan], 1.0, 2.0), r"obstacle\.center: entry \[1\] is nan"),
        (([[0, 0]], 1.0, 2.0), r"obstacle\.center: expected a list of numbers, got shape"),
        (([0, 0], np.nan, 2.0), pin("obstacle.radius", r"\(nan\) must be finite")),
        (([0, 0], 1.0, "2"), r"obstacle\.detection_radius: expected a number, got '2'"),
    ],
)
def test_obstacle_rejects_bad_input(args, match):
    with pytest.raises(FormsimError, match=match):
        Obstacle(*args)
