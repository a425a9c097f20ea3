"""Formation (model/formation.py): realising distances, the error metric, shapes, errors."""

from __future__ import annotations

import numpy as np
import pytest

from formsim import Formation, FormsimError
from helpers import TETRA_H, pin, square_h


def test_formation_points_realise_distances():
    for f in (
        Formation(square_h(), 2),
        Formation(TETRA_H, 3),
        Formation.shape("polygon", 6, side=2.0),
        Formation.shape("cube", 8, dim=3),
    ):
        p = f.points
        d = np.sqrt(((p[:, None] - p[None]) ** 2).sum(-1))
        assert np.allclose(d, f.distances, atol=1e-9)
        assert f.error(p) < 1e-9
        assert p.shape == (f.n, f.dim)


def test_formation_error_metric():
    f = Formation(square_h(), 2)
    x = np.array([[0, 0], [4, 0], [4, 4], [0, 4.5]])
    # Largest deviation: |x_3 - x_0| = 4.5 vs 4 and |x_1 - x_3| = sqrt(16 + 20.25) vs 4√2.
    expect = max(0.5, abs(np.hypot(4, 4.5) - 4 * np.sqrt(2)), abs(np.hypot(4, 0.5) - 4))
    assert f.error(x) == pytest.approx(expect, rel=1e-14)


@pytest.mark.parametrize(
    "h, dim, match",
    [
        (
            [[0, 1, 3], [1, 0, 1], [3, 1, 0]],
            2,
            r"formation\.distances: no point set realises these distances: entries break the "
            r"triangle inequality: h\[0\]\[2\] > h\[0\]\[1\] \+ h\[1\]\[2\]",
        ),
        (
            TETRA_H,
            2,
            r"formation\.distances: these distances need 3 dimensions but agents "
            r"live in 2-D",
        ),
        ([[0, 1], [2, 0]], 2, r"entries \[0\]\[1\] \(1\) and \[1\]\[0\] \(2\) differ"),
        ([[1, 1], [1, 0]], 2, r"entry \[0\]\[0\] is 1; the diagonal must be 0"),
        ([[0, 0], [0, 0]], 2, r"entry \[0\]\[1\] is 0; desired distances must be > 0"),
        ([[0, -1], [-1, 0]], 2, r"entry \[0\]\[1\] is -1; desired distances must be > 0"),
        ([[0, 1, 1], [1, 0, 1]], 2, r"formation\.distances: must be square"),
        ([[0, np.nan], [np.nan, 0]], 2, r"formation\.distances: entry \[0\]\[1\] is nan"),
    ],
)
def test_formation_rejects_bad_distances(h, dim, match):
    with pytest.raises(FormsimError, match=match):
        Formation(h, dim)


def test_formation_regular_pentagon_needs_two_dimensions():
    pent = Formation.shape("polygon", 5).distances
    with pytest.raises(FormsimError, match="need 2 dimensions but agents live in 1-D"):
        Formation(pent, 1)
    assert Formation(pent, 3).dim == 3  # a planar formation also fits in 3-D


def test_formation_other_errors():
    with pytest.raises(FormsimError, match=pin("dim", r"\(0\) must be a positive integer")):
        Formation([[0, 1], [1, 0]], 0)
    with pytest.raises(FormsimError, match=r"formation\.template: points 0 and 2 coincide"):
        Formation.from_points([[0, 0], [1, 0], [0, 0]])
    with pytest.raises(FormsimError, match=r"formation\.shape: 'tetrahedron' needs dim >= 3"):
        Formation.shape("tetrahedron", 4, dim=2)
    with pytest.raises(FormsimError, match=r"formation\.shape: a cube has 8 agents, not 4"):
        Formation.shape("cube", 4, dim=3)
    with pytest.raises(FormsimError, match=r"formation\.shape: unknown shape 'hexagon'"):
        Formation.shape("hexagon", 6)
