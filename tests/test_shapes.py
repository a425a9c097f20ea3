"""Convex obstacle cores (formsim.model.shapes) and their compiled twin (backends.shapes).

Closest points against brute force (boundary sampling refined by zooming, and
scipy.optimize over the hull's convex weights) and against the projection's optimality
condition; the numba twin against numpy to 1e-12; the exact step minimum against dense
sampling of ``u``, on random curves and on curves that pass a vertex, touch an edge or a
face, enter the core or start inside it; ``from_table``'s errors.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial import Delaunay

from formsim.backends import shapes as B
from formsim.errors import FormsimError
from formsim.model.shapes import (
    FEATURE_CODES,
    FEATURE_TOL,
    KIND_CODES,
    Shape,
    ShapePack,
    pack_shapes,
)


def _rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence(seed))


def _shapes(dim: int) -> list[Shape]:
    rng = _rng(100 + dim)
    if dim == 2:
        return [
            Shape.segment([-1.0, 0.2], [1.2, -0.4]),
            Shape.box([2.0, 1.0], angle=0.4),
            Shape.polygon(1.5 * rng.normal(size=(12, 2))),
        ]
    sphere = rng.normal(size=(14, 3))
    sphere /= np.linalg.norm(sphere, axis=1)[:, None]
    return [
        Shape.segment([-1.0, 0.2, 0.1], [1.2, -0.4, 0.5]),
        Shape.box([2.0, 1.0, 1.5]),
        Shape.polyhedron(1.5 * sphere),
    ]


SHAPES = {d: _shapes(d) for d in (2, 3)}
CASES = [(d, k) for d in (2, 3) for k in range(3)]
IDS = [f"{d}d-{SHAPES[d][k].kind}" for d, k in CASES]


def _outside(shape: Shape, x: np.ndarray) -> np.ndarray:
    """Points of ``x`` outside the core, decided by scipy's Delaunay (not the code tested)."""
    if shape.kind == "segment":
        return np.ones(len(x), dtype=bool)
    return Delaunay(shape.vertices).find_simplex(x) < 0


def _boundary_cells(shape: Shape) -> list[np.ndarray]:
    """Simplices covering the boundary: segment, edges (2-D) or hull triangles (3-D)."""
    if shape.kind == "segment":
        return [shape.vertices]
    if shape.dim == 2:
        return [shape.vertices[e] for e in shape.edges]
    return [shape.vertices[f] for f in shape.faces]


def _brute_cell(x: np.ndarray, cell: np.ndarray) -> float:
    """Smallest squared distance from ``x`` to samples of a segment (2 points) or a
    triangle (3 points): a grid over the cell, then grids half as wide around the best
    sample, 30 times (the squared distance is convex on the cell)."""
    m = len(cell) - 1
    grid = np.linspace(-1.0, 1.0, 41)
    centre, half, best = np.full(m, 0.5), 0.5, np.inf
    for _ in range(30):
        axes = np.meshgrid(*[centre[i] + half * grid for i in range(m)], indexing="ij")
        lam = np.clip(np.stack([a.ravel() for a in axes], axis=1), 0.0, 1.0)
        total = lam.sum(1)
        lam[total > 1] /= total[total > 1, None]  # onto the simplex
        pts = cell[0] + lam @ (cell[1:] - cell[0])
        d2 = ((pts - x) ** 2).sum(1)
        j = int(np.argmin(d2))
        best = min(best, float(d2[j]))
        centre, half = lam[j], half / 2
    return best


def _optimize_distance(shape: Shape, x: np.ndarray) -> float:
    """``dist(x, hull(vertices))`` by SLSQP over the convex weights of the vertices."""
    V = shape.vertices
    n = len(V)
    res = minimize(
        lambda w: ((x - w @ V) ** 2).sum(),
        np.full(n, 1.0 / n),
        jac=lambda w: -2.0 * V @ (x - w @ V),
        method="SLSQP",
        bounds=[(0.0, 1.0)] * n,
        constraints=[{"type": "eq", "fun": lambda w: w.sum() - 1.0, "jac": lambda w: np.ones(n)}],
        options={"ftol": 1e-15, "maxiter": 1000},
    )
    return float(np.sqrt(res.fun))


def _curve(R: np.ndarray, u: np.ndarray) -> np.ndarray:
    return sum(R[c] * u[:, None] ** c for c in range(len(R)))


def _sampled_min(shape: Shape, R: np.ndarray) -> float:
    """The smallest ``δ²`` on 10^5 + 1 samples of ``u``, each of the five lowest local
    minima of the samples refined by 10^4 samples over its two neighbouring spacings."""
    u = np.linspace(0.0, 1.0, 100_001)
    d2 = shape.distance(_curve(R, u)) ** 2
    low = np.flatnonzero(
        np.r_[True, d2[1:] <= d2[:-1]] & np.r_[d2[:-1] <= d2[1:], True]
    )  # local minima of the samples
    best = float(d2.min())
    h = u[1] - u[0]
    for i in low[np.argsort(d2[low])][:5]:
        fine = np.linspace(max(0.0, u[i] - h), min(1.0, u[i] + h), 10_001)
        best = min(best, float((shape.distance(_curve(R, fine)) ** 2).min()))
    return best


# ------------------------------------------------------------------ construction
def test_the_compiled_codes_are_the_models():
    assert (B._INSIDE, B._VERTEX, B._EDGE, B._FACE) == tuple(
        FEATURE_CODES[k] for k in ("inside", "vertex", "edge", "face")
    )
    assert B.FEATURE_TOL == FEATURE_TOL
    assert sorted(KIND_CODES.values()) == [0, 1, 2, 3]


@pytest.mark.parametrize(("d", "k"), CASES, ids=IDS)
def test_features_describe_a_convex_core(d, k):
    s = SHAPES[d][k]
    V = s.vertices
    A, b = s.halfspaces
    assert np.allclose(np.linalg.norm(A, axis=1), 1.0)
    assert np.all(A @ V.T <= b[:, None] + 1e-12)  # every vertex is in K
    tight = (np.abs(A @ V.T - b[:, None]) < 1e-12).sum(0)
    assert np.all(tight >= d)  # ... and a corner of it
    if s.kind != "segment":
        assert np.all(A @ V.mean(0) < b)  # the centroid is strictly inside
    if d == 3 and s.kind != "segment":
        assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0)
        tri = V[s.faces]
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        assert np.all(np.einsum("ij,ij->i", cross, s.normals) > 0)  # counter-clockwise
        assert np.all(np.einsum("ij,ij->i", tri.mean(1) - V.mean(0), s.normals) > 0)
        planes = len(b)
        assert len(V) - len(s.edges) + planes == 2  # Euler, with the planar faces
    if s.kind == "box" and d == 3:
        assert (len(V), len(s.edges), len(s.faces), len(b)) == (8, 12, 12, 6)
    for field in ("vertices", "edges", "faces", "normals", "A", "b"):
        assert not getattr(s, field).flags.writeable


def test_a_polygon_of_non_convex_points_is_their_hull():
    star = [[0, 2], [0.5, 0.5], [2, 0], [0.5, -0.5], [0, -2], [-0.5, -0.5], [-2, 0], [-0.5, 0.5]]
    s = Shape.polygon(star)
    assert len(s.vertices) == 4
    assert s.distance(np.array([[1.0, 1.0]]))[0] == 0.0  # inside the hull, outside the star


def test_a_polyhedron_drops_points_inside_and_keeps_only_real_edges():
    cube = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    s = Shape.polyhedron(np.vstack([cube, [[0.5, 0.5, 0.5], [0.2, 0.3, 0.4]]]))
    assert len(s.vertices) == 8 and len(s.edges) == 12 and len(s.b) == 6


# ------------------------------------------------------------------ closest points
@pytest.mark.parametrize(("d", "k"), CASES, ids=IDS)
def test_closest_matches_dense_boundary_sampling(d, k):
    s = SHAPES[d][k]
    x = _rng(10 * d + k).uniform(-3.0, 3.0, size=(40, d))
    x = x[_outside(s, x)][:20]
    _, dist = s.closest(x)
    cells = _boundary_cells(s)
    for xi, di in zip(x, dist, strict=True):
        brute = np.sqrt(min(_brute_cell(xi, c) for c in cells))
        assert di <= brute + 1e-12
        assert brute - di <= 1e-6


@pytest.mark.parametrize(("d", "k"), CASES, ids=IDS)
def test_closest_matches_scipy_optimize(d, k):
    s = SHAPES[d][k]
    x = _rng(20 * d + k).uniform(-3.0, 3.0, size=(25, d))
    _, dist = s.closest(x)
    ref = np.array([_optimize_distance(s, xi) for xi in x])
    assert np.abs(dist - ref).max() <= 1e-6


@pytest.mark.parametrize(("d", "k"), CASES, ids=IDS)
def test_the_closest_point_satisfies_the_projection_condition(d, k):
    """``p*`` is in K and ``(x − p*)·(v − p*) <= 0`` for every vertex ``v``: the
    optimality condition of the projection onto a convex hull."""
    s = SHAPES[d][k]
    x = _rng(30 * d + k).uniform(-3.0, 3.0, size=(500, d))
    p, dist = s.closest(x)
    assert np.allclose(np.linalg.norm(x - p, axis=1), dist, rtol=0, atol=1e-14)
    A, b = s.halfspaces
    assert np.all(p @ A.T <= b + 1e-10)
    gap = np.einsum("nd,nvd->nv", x - p, s.vertices[None] - p[:, None])
    assert gap.max() <= 1e-10
    inside = ~_outside(s, x)
    assert np.all(dist[inside] == 0.0) and np.array_equal(p[inside], x[inside])


@pytest.mark.parametrize(("d", "k"), CASES, ids=IDS)
def test_the_hessian_of_delta_squared_matches_finite_differences(d, k):
    s = SHAPES[d][k]
    x = _rng(40 * d + k).uniform(-3.0, 3.0, size=(60, d))
    h = 1e-4
    eye = np.eye(d)

    def d2(y):
        return s.distance(y) ** 2

    hess = s.hessian(x)
    codes, dirs = s.feature(x)
    steps = [a * eye[i] + bb * eye[j] for i in range(d) for j in range(d)
             for a in (-1, 1) for bb in (-1, 1)]  # fmt: skip
    checked = 0
    for xi, H, c, u in zip(x, hess, codes, dirs, strict=True):
        sc, su = s.feature(xi + h * np.array(steps))
        if np.any(sc != c) or np.abs(su - u).max() > 0:
            continue  # the stencil straddles a change of feature, where ∂²δ² jumps
        fd = np.empty((d, d))
        for i in range(d):
            for j in range(d):
                pts = np.array(
                    [xi + h * (a * eye[i] + bb * eye[j]) for a in (1, -1) for bb in (1, -1)]
                )
                v = d2(pts)
                fd[i, j] = (v[0] - v[1] - v[2] + v[3]) / (4 * h * h)
        assert np.abs(fd - H).max() <= 1e-5
        checked += 1
    assert checked >= 40


# ------------------------------------------------------------------ the numba twin
@pytest.mark.parametrize("d", [2, 3])
def test_the_compiled_closest_point_and_feature_match_numpy(d):
    shapes = SHAPES[d]
    pk = pack_shapes(shapes, d)
    out_p, out_dir = np.zeros(d), np.zeros(d)
    x = _rng(50 + d).uniform(-3.0, 3.0, size=(300, d))
    for k, s in enumerate(shapes):
        p, dist = s.closest(x)
        code, direction = s.feature(x)
        for i, xi in enumerate(x):
            assert B.shape_closest(k, xi, pk, out_p) == pytest.approx(dist[i] ** 2, abs=1e-12)
            assert np.abs(out_p - p[i]).max() <= 1e-12
            d2, c = B.shape_feature(k, xi, pk, out_p, out_dir)
            assert c == code[i]
            assert abs(d2 - dist[i] ** 2) <= 1e-12
            assert np.abs(out_dir - direction[i]).max() <= 1e-12


@pytest.mark.parametrize(("d", "k"), CASES, ids=IDS)
def test_step_min_never_exceeds_dense_sampling_and_the_twins_agree(d, k):
    s = SHAPES[d][k]
    pk = pack_shapes(SHAPES[d], d)
    W = B.step_scratch(12, d)
    rng = _rng(60 * d + k)
    for trial in range(6):
        q = 3 + trial % 2  # cubic and quartic
        R = rng.normal(size=(q + 1, d)) * np.array([2.5, 3.0, 2.0, 1.0, 1.0])[: q + 1, None]
        u, val = s.step_min(R)
        sampled = _sampled_min(s, R)
        assert val <= sampled + 1e-12 * max(1.0, sampled)
        assert sampled - val <= 1e-9
        at_u = s.distance(_curve(R, np.array([u]))) ** 2
        assert abs(at_u[0] - val) <= 1e-10 * max(1.0, val)
        uc, vc = B.shape_step_min(k, R, q, pk, W)
        assert abs(vc - val) <= 1e-12 * max(1.0, val)
        at_uc = s.distance(_curve(R, np.array([uc]))) ** 2
        assert abs(at_uc[0] - vc) <= 1e-10 * max(1.0, vc)


def _both_step_mins(shape: Shape, R: np.ndarray):
    pk = pack_shapes([shape], shape.dim)
    W = B.step_scratch(len(R) - 1, shape.dim)
    return shape.step_min(R), B.shape_step_min(0, R, len(R) - 1, pk, W)


def test_step_min_of_curves_through_a_vertex_is_zero_there():
    """``r(u) = v + s t + (s² + s³/2) m``, ``s = u − u0``, with ``m`` in the vertex's normal
    cone and ``t ⟂ m``: the tight rows sum to ``(s² + s³/2) Σ a_i·m > 0`` for ``s ≠ 0``, so
    the cubic stays outside but at ``u0``, where it passes the vertex."""
    for s in (SHAPES[2][1], SHAPES[2][2], SHAPES[3][1], SHAPES[3][2]):
        for v in range(0, len(s.vertices), 3):
            m = _corner_cone(s, v)
            t = np.linalg.svd(m[None])[2][1]
            u0 = 0.37
            R = np.zeros((4, s.dim))
            R[0] = s.vertices[v] - u0 * t + (u0**2 - 0.5 * u0**3) * m
            R[1] = t + (-2 * u0 + 1.5 * u0**2) * m
            R[2] = (1 - 1.5 * u0) * m
            R[3] = 0.5 * m
            for u, val in _both_step_mins(s, R):
                assert val <= 1e-12
                assert abs(u - u0) <= 1e-5


def _corner_cone(shape: Shape, v: int) -> np.ndarray:
    """A unit direction in the normal cone of vertex ``v``: the mean of its tight rows."""
    A, b = shape.halfspaces
    tight = np.abs(A @ shape.vertices[v] - b) < 1e-12
    m = A[tight].sum(0)
    return m / np.linalg.norm(m)


@pytest.mark.parametrize("d", [2, 3])
def test_step_min_of_a_curve_passing_a_box_corner(d):
    """Within the corner's normal cone ``δ² = ‖r − v‖² = h² + |t|² (u − u0)²``."""
    s = SHAPES[d][1]
    v = 0
    m = _corner_cone(s, v)  # the box's corner rows are orthonormal: a_i·m = 1/sqrt(d)
    h, u0 = 0.3, 0.62
    # A direction normal to m, short enough that a_i·(h m + (u − u0) t) >= 0 on [0, 1]:
    # the curve stays in the corner's normal cone.
    t = np.linalg.svd(m[None])[2][1] * 0.5 * h / np.sqrt(d)
    R = np.array([s.vertices[v] + h * m - u0 * t, t, np.zeros(d), np.zeros(d)])
    u = np.linspace(0.0, 1.0, 11)
    expected = h**2 + (t @ t) * (u - u0) ** 2
    assert np.abs(s.distance(_curve(R, u)) ** 2 - expected).max() < 1e-12
    for u, val in _both_step_mins(s, R):
        assert val == pytest.approx(h * h, abs=1e-13)
        assert abs(u - u0) <= 1e-6


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("h", [0.0, 0.25])
def test_step_min_of_a_curve_tangent_to_an_edge(d, h):
    """``r(u) = a + (0.3 + 0.4 u) e + m (h + 2 (u − u0)^2)`` with ``m`` normal to the edge
    and in its normal cone: ``δ² = (h + 2 (u − u0)²)²``, least ``h²`` at ``u0`` (a double
    root of ``δ²`` when ``h = 0``)."""
    s = SHAPES[d][1]
    A, b = s.halfspaces
    ia, ib = s.edges[0]
    a, e = s.vertices[ia], s.vertices[ib] - s.vertices[ia]
    on_edge = np.abs(A @ (a + 0.5 * e) - b) < 1e-12
    m = A[on_edge].sum(0)
    m /= np.linalg.norm(m)
    assert abs(m @ e) < 1e-12
    u0 = 0.45
    R = np.array([a + 0.3 * e + m * (h + 2 * u0**2), 0.4 * e - 4 * u0 * m, 2 * m])
    for u, val in _both_step_mins(s, R):
        assert val == pytest.approx(h * h, abs=1e-12)
        assert abs(u - u0) <= (1e-6 if h else 1e-3)  # h = 0: 4 (u − u0)^4, flat


@pytest.mark.parametrize("h", [0.0, 0.4])
def test_step_min_of_a_quartic_tangent_to_a_face(h):
    """Over the box's +x face: ``x(u) = 1 + h + (u − u0)^4``, flat at the minimum."""
    s = SHAPES[3][1]
    u0 = 0.7
    R = np.zeros((5, 3))
    R[:, 0] = [1 + h + u0**4, -4 * u0**3, 6 * u0**2, -4 * u0, 1.0]
    R[0, 1], R[1, 1], R[0, 2] = -0.3, 0.5, 0.2
    for u, val in _both_step_mins(s, R):
        assert val == pytest.approx(h * h, abs=1e-12)
        # flat: (h + (u − u0)^4)^2 is within rounding of h^2 over |u − u0| < 1e-4
        # (h = 0.4) and over |u − u0| < 1e-2 (h = 0)
        assert abs(u - u0) <= (1e-3 if h else 5e-2)


@pytest.mark.parametrize(("d", "k"), [(2, 1), (2, 2), (3, 1), (3, 2)])
def test_step_min_is_zero_for_a_curve_that_enters_or_starts_inside(d, k):
    s = SHAPES[d][k]
    far, c = np.full(d, 4.0), s.vertices.mean(0)
    through = np.array([far, 2 * (c - far), np.zeros(d)])  # through the centroid at 0.5
    for u, val in _both_step_mins(s, through):
        assert val <= 1e-12
        assert s.distance(_curve(through, np.array([u])))[0] <= 1e-6
    start = np.array([c, far])
    for u, val in _both_step_mins(s, start):
        assert (u, val) == (0.0, 0.0)


def test_the_compiled_step_min_refuses_a_small_workspace():
    s = SHAPES[2][1]
    pk = pack_shapes([s], 2)
    with pytest.raises(ValueError, match="step_scratch"):
        B.shape_step_min(0, np.ones((5, 2)), 4, pk, B.step_scratch(3, 2))


def test_step_min_refuses_a_curve_of_too_high_degree():
    with pytest.raises(FormsimError, match=r"q <= 12"):
        SHAPES[2][1].step_min(np.ones((14, 2)))


# ------------------------------------------------------------------ tables and packing
def test_from_table_builds_every_kind():
    box = Shape.from_table({"shape": "box", "size": [2, 1], "angle": 0.4, "center": [0, 0]}, 2, "o")
    assert np.allclose(box.vertices, SHAPES[2][1].vertices)
    seg = Shape.from_table({"shape": "segment", "points": [[0, 0, 0], [1, 0, 0]]}, 3, "o")
    assert seg.kind == "segment" and seg.dim == 3
    poly = Shape.from_table({"shape": "polygon", "points": [[0, 0], [1, 0], [0, 1]]}, 2, "o")
    assert poly.kind == "polygon" and len(poly.edges) == 3
    tet = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    ph = Shape.from_table({"shape": "polyhedron", "points": tet}, 3, "o")
    assert len(ph.faces) == 4 and len(ph.edges) == 6


@pytest.mark.parametrize(
    ("table", "dim", "match"),
    [
        ({"points": [[0, 0], [1, 0]]}, 2, r"^obs\[1\]\.shape: is missing; set shape = "),
        ({"shape": "ball"}, 2, r"^obs\[1\]\.shape \('ball'\) is not a shape; use \"segment\""),
        ({"shape": 3}, 2, r"^obs\[1\]\.shape \(.*\) is not a shape"),
        ({"shape": "segment"}, 2, r"^obs\[1\]\.points: is missing; a segment needs points ="),
        (
            {"shape": "segment", "points": [[0, 0]]},
            2,
            r"^obs\[1\]\.points: a segment needs exactly 2",
        ),
        ({"shape": "segment", "points": [[0, 0], [0, 0]]}, 2, r"^obs\[1\]\.points: the two ends"),
        (
            {"shape": "segment", "points": [[0, 0], [1, 0]]},
            3,
            r"^obs\[1\]\.points: every point needs 3",
        ),
        ({"shape": "segment", "points": [[0, 0], [1, "a"]]}, 2, r"^obs\[1\]\.points"),
        ({"shape": "box"}, 2, r"^obs\[1\]\.size: is missing; a box needs size = \[x, y\]"),
        ({"shape": "box", "size": [1, 2, 3]}, 2, r"^obs\[1\]\.size: needs 2 side lengths"),
        (
            {"shape": "box", "size": [1, -2]},
            2,
            r"^obs\[1\]\.size \(\[1.0, -2.0\]\) every side must be positive",
        ),
        ({"shape": "box", "size": [1, 2], "angle": "x"}, 2, r"^obs\[1\]\.angle: expected a number"),
        ({"shape": "box", "size": [1, 2, 3], "angle": 0.1}, 3, r"^obs\[1\]\.angle: 3-D boxes are"),
        ({"shape": "box", "size": [1, 2], "points": []}, 2, r"^obs\[1\]\.points: belongs to a"),
        ({"shape": "polygon", "points": [[0, 0], [1, 0], [2, 0]]}, 2, r"on one line"),
        ({"shape": "polygon", "points": [[0, 0], [1, 0]]}, 2, r"at least 3 points"),
        ({"shape": "polygon", "points": [[0, 0, 0]] * 4}, 3, r"^obs\[1\]\.shape: a polygon is 2-D"),
        ({"shape": "polygon", "size": [1, 1]}, 2, r"^obs\[1\]\.size: belongs to a box"),
        ({"shape": "polygon", "angle": 1.0}, 2, r"^obs\[1\]\.angle: belongs to a 2-D box"),
        ({"shape": "polyhedron", "points": [[0, 0]] * 4}, 2, r"a polyhedron is 3-D; use"),
        (
            {"shape": "polyhedron", "points": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]]},
            3,
            r"^obs\[1\]\.points: the points lie in one plane",
        ),
    ],
)
def test_from_table_errors_name_the_key_and_the_fix(table, dim, match):
    with pytest.raises(FormsimError, match=match) as info:
        Shape.from_table(table, dim, "obs[1]")
    assert "\n" not in str(info.value)


def test_pack_shapes_pads_and_refuses_mixed_dimensions():
    pk = pack_shapes(SHAPES[3], 3)
    assert isinstance(pk, ShapePack)
    assert pk.kind.tolist() == [KIND_CODES[s.kind] for s in SHAPES[3]]
    assert pk.vertices.shape == (3, max(len(s.vertices) for s in SHAPES[3]), 3)
    assert pk.n_faces.tolist() == [len(s.faces) for s in SHAPES[3]]
    with pytest.raises(FormsimError, match=r"shapes\[0\]: is 2-D in a 3-D pack"):
        pack_shapes([SHAPES[2][0]], 3)
    with pytest.raises(FormsimError, match=r"shapes\[0\]: expected a Shape"):
        pack_shapes([1], 2)
