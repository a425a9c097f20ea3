"""Convex obstacle cores beyond the ball: segments (walls), boxes, convex polygons (2-D) and
convex polyhedra (3-D), as pure geometry (docs/equations.md §7).

An obstacle is a convex *core* ``K``, given in local coordinates around its centre ``c(t)``
(a ball is the core ``{0}``), a rounding radius ``r >= 0`` and a detection radius
``R > r``. The distance

    δ(x) = dist(x − c, K) = ‖x − c − p*‖,   p* = argmin_{p ∈ K} ‖x − c − p‖

takes the place of ``‖x_i − O_k‖`` in Wang & Li 2020, eqs. (13)-(14): the clearance is
``δ − r``, a collision is ``δ <= r``, and the obstacle force is the ball's formula with
``(x − O_k)`` replaced by ``(x − c − p*)`` (``∇ δ² = 2 (x − c − p*)``: ``δ²`` is C¹ for a
convex core). The key primitive is therefore the closest point, :meth:`Shape.closest`;
:meth:`Shape.step_min` gives the exact minimum of ``δ²`` along a polynomial curve (an
integrator step's dense output) and :meth:`Shape.hessian` the curvature ``∂²(δ²)/∂x²`` that a
control barrier function needs. Everything here works in the core's local frame: the
caller subtracts ``c(t)``.

Features and the exterior case
------------------------------
Outside ``K`` the closest point lies in the relative interior of exactly one *feature* of
the boundary: a vertex, an edge (in 2-D the edges are the facets) or, in 3-D, a triangular
face. ``δ²`` is then the minimum over features of the vertex distance ``‖x − v‖²``, the
line distance of an edge restricted to where the projection parameter ``t ∈ [0, 1]``, and
the plane distance of a face restricted to where the barycentric coordinates are
``>= 0``. Inside (``A x <= b``), ``p* = x`` and ``δ = 0``. The restrictions are tested
with a tolerance of :data:`FEATURE_TOL` (dimensionless, on ``t`` and on the barycentric
coordinates), so that a point whose foot falls on the shared diagonal of two coplanar
triangles is not lost to rounding; ``p*`` may then lie outside ``K`` by about
``1e-12`` times the feature's size. Ties go to the face, then the edge, then the vertex.

The compiled twin is :mod:`formsim.backends.shapes`, which reads :func:`pack_shapes`;
``tests/test_shapes.py`` pins the two together and both against brute force.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, final

import numpy as np
from numpy.polynomial import polynomial as npoly
from scipy.spatial import ConvexHull, QhullError

from ..checks import bounded, describe, real_array, real_scalar
from ..errors import FormsimError

__all__ = [
    "Shape",
    "ShapePack",
    "pack_shapes",
    "KIND_CODES",
    "FEATURE_CODES",
    "FEATURE_TOL",
    "MAX_CURVE_DEGREE",
]

#: The integer code of each kind in :class:`ShapePack` (``kind``).
KIND_CODES = {"segment": 0, "box": 1, "polygon": 2, "polyhedron": 3}
#: Which feature holds the closest point: ``∂²(δ²)/∂x²`` is ``0`` inside, ``2 I`` at a
#: vertex, ``2 (I − e eᵀ)`` on an edge of unit direction ``e``, ``2 n nᵀ`` on a face of
#: unit normal ``n``.
FEATURE_CODES = {"inside": 0, "vertex": 1, "edge": 2, "face": 3}
#: Slack on the dimensionless feature restrictions (edge parameter, barycentric weights).
FEATURE_TOL = 1e-12
#: The highest degree ``q`` of a curve that :meth:`Shape.step_min` takes.
MAX_CURVE_DEGREE = 12

_INSIDE, _VERTEX, _EDGE, _FACE = 0, 1, 2, 3
# Two hull triangles whose unit normals agree to this are one planar face: the edge
# between them is a diagonal, not an edge of the core.
_COPLANAR = 1e-12
_SHAPE_KEYS = {
    "segment": ("points",),
    "box": ("size", "angle"),
    "polygon": ("points",),
    "polyhedron": ("points",),
}
_OWNER = {"points": "a segment, polygon or polyhedron", "size": "a box", "angle": "a 2-D box"}


def _frozen(a: np.ndarray, dtype=float) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=dtype)
    a.setflags(write=False)
    return a


@final
@dataclass(frozen=True, eq=False)
class Shape:
    """A convex core ``K`` in local coordinates, with its boundary features.

    Build one with :meth:`segment`, :meth:`box`, :meth:`polygon`, :meth:`polyhedron` or
    :meth:`from_table`; the fields are read-only arrays.

    Attributes
    ----------
    kind
        ``"segment"``, ``"box"``, ``"polygon"`` or ``"polyhedron"``.
    vertices
        ``(V, d)`` the core's extreme points, m (local coordinates).
    edges
        ``(E, 2)`` int, vertex indices of each edge of the core (in 2-D the facets; in
        3-D the hull's triangle edges between faces that are not coplanar).
    faces
        ``(F, 3)`` int, the 3-D hull's triangles, counter-clockwise seen from outside;
        ``(0, 3)`` in 2-D and for a segment.
    normals
        ``(F, d)`` the faces' outward unit normals.
    A, b
        ``(H, d)`` and ``(H,)``: ``K = {x : A x <= b}`` with unit rows (a segment's
        rows pin it to its line: it has no interior).
    """

    kind: str
    vertices: np.ndarray
    edges: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    A: np.ndarray
    b: np.ndarray

    # ----------------------------------------------------------------- constructors
    @classmethod
    def segment(cls, a, b, *, field: str = "shape") -> Shape:
        """The segment from ``a`` to ``b`` (a wall in 2-D, a rod in 3-D).

        Parameters
        ----------
        a, b
            ``(d,)`` its ends, m, ``d`` = 2 or 3, distinct.
        field
            The name errors give the ends (``"<field>.points"``).
        """
        key = f"{field}.points"
        ends = [_point(key, a, 0), _point(key, b, 1)]
        if ends[0].size != ends[1].size:
            raise FormsimError(key, "both ends need the same number of coordinates")
        pts = np.array(ends)
        e = pts[1] - pts[0]
        if not np.any(e != 0):
            raise FormsimError(key, "the two ends coincide; give two distinct points")
        u = e / np.linalg.norm(e)
        # The orthonormal complement of u: the rows that pin K to the segment's line.
        comp = np.linalg.svd(u[None, :])[2][1:]
        A = np.vstack([u, -u, comp, -comp])
        b = np.concatenate([[u @ pts[1], -(u @ pts[0])], comp @ pts[0], -(comp @ pts[0])])
        d = pts.shape[1]
        return cls(
            "segment",
            _frozen(pts),
            _frozen([[0, 1]], np.int64),
            _frozen(np.zeros((0, 3)), np.int64),
            _frozen(np.zeros((0, d))),
            _frozen(A),
            _frozen(b),
        )

    @classmethod
    def box(cls, size, angle: float = 0.0, *, field: str = "shape") -> Shape:
        """The box of side lengths ``size`` centred on the local origin.

        Parameters
        ----------
        size
            ``(d,)`` positive side lengths, m (``[w, h]`` or ``[w, h, depth]``).
        angle
            2-D only: the rotation of the box, rad, counter-clockwise. 3-D boxes are
            axis-aligned (use :meth:`polyhedron` for a turned one).
        field
            The name errors give the box (``"<field>.size"``).
        """
        s = real_array(f"{field}.size", size, ndim=1)
        if s.size not in (2, 3):
            raise FormsimError(f"{field}.size", f"needs 2 or 3 side lengths, got {s.size}")
        bounded(f"{field}.size", s)
        if np.any(s <= 0):
            raise FormsimError(f"{field}.size", f"({s.tolist()}) every side must be positive")
        ang = real_scalar(f"{field}.angle", angle)
        half = 0.5 * s
        if s.size == 2:
            c, si = np.cos(ang), np.sin(ang)
            rot = np.array([[c, -si], [si, c]])
            corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half @ rot.T
            return cls._hull2("box", corners, f"{field}.size")
        if ang != 0.0:
            raise FormsimError(f"{field}.angle", "3-D boxes are axis-aligned; remove angle")
        signs = np.array([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)])
        return cls._hull3("box", signs * half, f"{field}.size")

    @classmethod
    def polygon(cls, vertices, *, field: str = "shape") -> Shape:
        """The convex hull of 2-D points: a convex polygon.

        Parameters
        ----------
        vertices
            ``(V, 2)`` points, m, in any order, not all on one line. A non-convex input
            is not refused: its convex hull is taken (points inside it are dropped).
        field
            The name errors give the points (``"<field>.points"``).
        """
        key = f"{field}.points"
        pts = bounded(key, real_array(key, vertices, ndim=2))
        if pts.shape[1] != 2:
            raise FormsimError(key, f"a polygon is 2-D: give [x, y] points, got {pts.shape[1]}")
        if pts.shape[0] < 3:
            raise FormsimError(key, f"a polygon needs at least 3 points, got {pts.shape[0]}")
        return cls._hull2("polygon", pts, key)

    @classmethod
    def polyhedron(cls, vertices, *, field: str = "shape") -> Shape:
        """The convex hull of 3-D points: a convex polyhedron, triangulated.

        Parameters
        ----------
        vertices
            ``(V, 3)`` points, m, in any order, not all in one plane; points inside the
            hull are dropped.
        field
            The name errors give the points (``"<field>.points"``).
        """
        key = f"{field}.points"
        pts = bounded(key, real_array(key, vertices, ndim=2))
        if pts.shape[1] != 3:
            raise FormsimError(
                key, f"a polyhedron is 3-D: give [x, y, z] points, got {pts.shape[1]}"
            )
        if pts.shape[0] < 4:
            raise FormsimError(key, f"a polyhedron needs at least 4 points, got {pts.shape[0]}")
        return cls._hull3("polyhedron", pts, key)

    @classmethod
    def from_table(cls, table: dict, dim: int, field: str) -> Shape:
        """Read a core from a scenario table.

        Parameters
        ----------
        table
            ``{shape = "segment", points = [[x, y], [x, y]]}``, ``{shape = "box", size =
            [w, h(, depth)], angle = rad}`` (angle 2-D only, default 0), ``{shape =
            "polygon", points = [...]}`` (2-D) or ``{shape = "polyhedron", points =
            [...]}`` (3-D). Keys other than ``shape``, ``points``, ``size`` and ``angle``
            are left to the caller (an obstacle's ``center``, ``radius``...).
        dim
            The scenario's dimension, 2 or 3.
        field
            The table's path for error messages (``"obstacles[2]"``).

        Raises
        ------
        FormsimError
            Naming the key (``obstacles[2].size``) and the fix, in one line.
        """
        if not isinstance(table, dict):
            raise FormsimError(field, f"expected a table, got {describe(table)}")
        if dim not in (2, 3):
            raise FormsimError(f"{field}.shape", f"shapes are 2-D or 3-D, not {dim}-D")
        if "shape" not in table:
            raise FormsimError(
                f"{field}.shape",
                'is missing; set shape = "segment", "box", "polygon" or "polyhedron"',
            )
        kind = table["shape"]
        if not isinstance(kind, str) or kind not in _SHAPE_KEYS:
            raise FormsimError(
                f"{field}.shape",
                f'({describe(kind)}) is not a shape; use "segment", "box", "polygon" or '
                '"polyhedron"',
            )
        for key in ("points", "size", "angle"):
            if key in table and key not in _SHAPE_KEYS[kind]:
                raise FormsimError(
                    f"{field}.{key}", f"belongs to {_OWNER[key]}, not a {kind}; remove it"
                )
        if kind == "box":
            if "size" not in table:
                raise FormsimError(
                    f"{field}.size", f"is missing; a box needs size = [{_names(dim)}] (m)"
                )
            size = real_array(f"{field}.size", table["size"], ndim=1)
            if size.size != dim:
                raise FormsimError(
                    f"{field}.size", f"needs {dim} side lengths [{_names(dim)}], got {size.size}"
                )
            if "angle" in table and dim == 3:
                raise FormsimError(f"{field}.angle", "3-D boxes are axis-aligned; remove angle")
            return cls.box(size, table.get("angle", 0.0), field=field)
        key = f"{field}.points"
        if "points" not in table:
            example = f"[[{_names(dim)}], ...]"
            raise FormsimError(key, f"is missing; a {kind} needs points = {example} (m)")
        if kind == "polygon" and dim != 2:
            raise FormsimError(f"{field}.shape", 'a polygon is 2-D; use "polyhedron" in 3-D')
        if kind == "polyhedron" and dim != 3:
            raise FormsimError(f"{field}.shape", 'a polyhedron is 3-D; use "polygon" in 2-D')
        pts = real_array(key, table["points"], ndim=2)
        if pts.shape[1] != dim:
            raise FormsimError(
                key, f"every point needs {dim} coordinates [{_names(dim)}], got {pts.shape[1]}"
            )
        if kind == "segment":
            if pts.shape[0] != 2:
                raise FormsimError(
                    key, f"a segment needs exactly 2 points (its ends), got {pts.shape[0]}"
                )
            return cls.segment(pts[0], pts[1], field=field)
        if kind == "polygon":
            return cls.polygon(pts, field=field)
        return cls.polyhedron(pts, field=field)

    @classmethod
    def _hull2(cls, kind: str, pts: np.ndarray, key: str) -> Shape:
        try:
            hull = ConvexHull(pts)
        except QhullError:
            raise FormsimError(key, "the points lie on one line; a polygon needs area") from None
        order = hull.vertices  # counter-clockwise in 2-D
        verts = pts[order]
        n = len(order)
        edges = np.stack([np.arange(n), (np.arange(n) + 1) % n], axis=1)
        e = verts[edges[:, 1]] - verts[edges[:, 0]]
        normal = np.stack([e[:, 1], -e[:, 0]], axis=1)  # outward for a counter-clockwise loop
        normal /= np.linalg.norm(normal, axis=1)[:, None]
        b = np.einsum("ij,ij->i", normal, verts[edges[:, 0]])
        return cls(
            kind,
            _frozen(verts),
            _frozen(edges, np.int64),
            _frozen(np.zeros((0, 3)), np.int64),
            _frozen(np.zeros((0, 2))),
            _frozen(normal),
            _frozen(b),
        )

    @classmethod
    def _hull3(cls, kind: str, pts: np.ndarray, key: str) -> Shape:
        try:
            hull = ConvexHull(pts)
        except QhullError:
            raise FormsimError(
                key, "the points lie in one plane; a polyhedron needs volume"
            ) from None
        keep = np.sort(hull.vertices)
        remap = np.full(len(pts), -1)
        remap[keep] = np.arange(len(keep))
        verts = pts[keep]
        tris = remap[hull.simplices]
        normals = hull.equations[:, :3] / np.linalg.norm(hull.equations[:, :3], axis=1)[:, None]
        # Orient every triangle counter-clockwise seen from outside (its normal's side).
        cross = np.cross(
            verts[tris[:, 1]] - verts[tris[:, 0]], verts[tris[:, 2]] - verts[tris[:, 0]]
        )
        flip = np.einsum("ij,ij->i", cross, normals) < 0
        tris[flip] = tris[flip][:, [0, 2, 1]]
        # An edge of the core separates two triangles that are not coplanar.
        owners: dict[tuple[int, int], list[int]] = {}
        for f, tri in enumerate(tris):
            for i in range(3):
                a, c = int(tri[i]), int(tri[(i + 1) % 3])
                owners.setdefault((min(a, c), max(a, c)), []).append(f)
        edges = [
            pair
            for pair, fs in sorted(owners.items())
            if len(fs) != 2 or normals[fs[0]] @ normals[fs[1]] < 1.0 - _COPLANAR
        ]
        b_all = np.einsum("ij,ij->i", normals, verts[tris[:, 0]])
        rows: list[int] = []
        scale = max(1.0, float(np.abs(verts).max()))
        for f in range(len(tris)):  # one halfspace per plane
            if not any(
                np.abs(normals[f] - normals[g]).max() < 1e-10
                and abs(b_all[f] - b_all[g]) < 1e-10 * scale
                for g in rows
            ):
                rows.append(f)
        return cls(
            kind,
            _frozen(verts),
            _frozen(np.array(edges).reshape(-1, 2), np.int64),
            _frozen(tris, np.int64),
            _frozen(normals),
            _frozen(normals[rows]),
            _frozen(b_all[rows]),
        )

    # ----------------------------------------------------------------- geometry
    @property
    def dim(self) -> int:
        """The dimension ``d`` of the core's space."""
        return self.vertices.shape[1]

    @property
    def halfspaces(self) -> tuple[np.ndarray, np.ndarray]:
        """``(A (H, d), b (H,))`` with ``K = {x : A x <= b}``."""
        return self.A, self.b

    def _features(self, x: np.ndarray):
        """``(p (n, d), δ² (n,), code (n,), index (n,))`` for points ``x (n, d)``.

        ``code`` is a :data:`FEATURE_CODES` value and ``index`` the feature's row in
        ``faces``, ``edges`` or ``vertices`` (-1 inside). Faces are tried first, then edges,
        then vertices; a later feature wins only when strictly nearer.
        """
        x = self._points(x)
        n = x.shape[0]
        best = np.full(n, np.inf)
        p = np.zeros_like(x)
        code = np.zeros(n, dtype=np.int64)
        index = np.full(n, -1, dtype=np.int64)

        def take(d2, foot, c):
            j = np.argmin(d2, axis=1)
            d2j = d2[np.arange(n), j]
            better = d2j < best
            best[better] = d2j[better]
            p[better] = foot[better, j[better]]
            code[better] = c
            index[better] = j[better]

        if len(self.faces):
            v0, e0, e1 = self._face_frames()
            w = x[:, None, :] - v0[None]  # (n, F, d)
            lam = self._barycentric(w, e0, e1)  # (n, F, 3)
            s = np.einsum("nfk,fk->nf", w, self.normals)
            ok = np.all(lam >= -FEATURE_TOL, axis=2)
            take(np.where(ok, s * s, np.inf), x[:, None, :] - s[..., None] * self.normals, _FACE)
        a = self.vertices[self.edges[:, 0]]
        e = self.vertices[self.edges[:, 1]] - a
        w = x[:, None, :] - a[None]  # (n, E, d)
        t = np.einsum("nek,ek->ne", w, e) / np.einsum("ek,ek->e", e, e)
        foot = a[None] + t[..., None] * e[None]
        ok = (t >= -FEATURE_TOL) & (t <= 1.0 + FEATURE_TOL)
        take(np.where(ok, ((x[:, None, :] - foot) ** 2).sum(-1), np.inf), foot, _EDGE)
        dv = ((x[:, None, :] - self.vertices[None]) ** 2).sum(-1)
        take(dv, np.broadcast_to(self.vertices, (n, *self.vertices.shape)), _VERTEX)
        inside = np.all(x @ self.A.T <= self.b, axis=1)
        p[inside], best[inside], code[inside], index[inside] = x[inside], 0.0, _INSIDE, -1
        return p, best, code, index

    def _points(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise FormsimError("x", f"expected points of shape (n, {self.dim}), got {x.shape}")
        return x

    def _face_frames(self):
        v0 = self.vertices[self.faces[:, 0]]
        return v0, self.vertices[self.faces[:, 1]] - v0, self.vertices[self.faces[:, 2]] - v0

    @staticmethod
    def _barycentric(w, e0, e1):
        """Barycentric weights ``(..., F, 3)`` of the feet of ``w = x − v0 (..., F, d)`` on
        the faces' planes (dot products with in-plane vectors ignore the normal part)."""
        d00 = np.einsum("fk,fk->f", e0, e0)
        d01 = np.einsum("fk,fk->f", e0, e1)
        d11 = np.einsum("fk,fk->f", e1, e1)
        d20 = np.einsum("...fk,fk->...f", w, e0)
        d21 = np.einsum("...fk,fk->...f", w, e1)
        den = d00 * d11 - d01 * d01
        l1 = (d11 * d20 - d01 * d21) / den
        l2 = (d00 * d21 - d01 * d20) / den
        return np.stack([1.0 - l1 - l2, l1, l2], axis=-1)

    def closest(self, x) -> tuple[np.ndarray, np.ndarray]:
        """The closest points of ``K`` and the distances to it.

        Parameters
        ----------
        x
            ``(n, d)`` points in local coordinates, m.

        Returns
        -------
        p
            ``(n, d)`` the closest point ``p*`` of ``K`` to each (``x`` itself inside).
        dist
            ``(n,)`` ``δ = ‖x − p*‖``, m (0 inside).
        """
        p, d2, _, _ = self._features(x)
        return p, np.sqrt(d2)

    def distance(self, x) -> np.ndarray:
        """``δ (n,)`` = ``dist(x, K)``, m, for points ``x (n, d)`` in local coordinates."""
        return self.closest(x)[1]

    def feature(self, x) -> tuple[np.ndarray, np.ndarray]:
        """Which feature holds ``p*``, for the curvature of ``δ²``.

        Parameters
        ----------
        x
            ``(n, d)`` points in local coordinates, m.

        Returns
        -------
        code
            ``(n,)`` int, a :data:`FEATURE_CODES` value.
        direction
            ``(n, d)`` the edge's unit direction for an edge, the face's outward unit
            normal for a face, zero otherwise.
        """
        x = self._points(x)
        _, _, code, index = self._features(x)
        direction = np.zeros_like(x)
        on_edge = code == _EDGE
        if on_edge.any():
            ends = self.edges[index[on_edge]]
            e = self.vertices[ends[:, 1]] - self.vertices[ends[:, 0]]
            direction[on_edge] = e / np.linalg.norm(e, axis=1)[:, None]
        on_face = code == _FACE
        direction[on_face] = self.normals[index[on_face]]
        return code, direction

    def hessian(self, x) -> np.ndarray:
        """``∂²(δ²)/∂x² (n, d, d)`` at points ``x (n, d)`` (dimensionless).

        ``0`` inside, ``2 I`` at a vertex, ``2 (I − e eᵀ)`` on an edge of unit direction
        ``e``, ``2 n nᵀ`` on a face of unit normal ``n``; ``δ²`` is C¹, and this jumps where
        the feature holding ``p*`` changes.
        """
        code, u = self.feature(x)
        eye = np.eye(self.dim)
        out = np.zeros((len(code), self.dim, self.dim))
        out[code == _VERTEX] = 2.0 * eye
        edge, face = code == _EDGE, code == _FACE
        out[edge] = 2.0 * (eye - u[edge, :, None] * u[edge, None, :])
        out[face] = 2.0 * u[face, :, None] * u[face, None, :]
        return out

    def step_min(self, R) -> tuple[float, float]:
        """The exact minimum of ``δ(r(u))²`` over ``u ∈ [0, 1]`` for a polynomial curve.

        Parameters
        ----------
        R
            ``(q + 1, d)`` the curve's coefficients, ``r(u) = Σ_c R[c] u^c``, in local
            coordinates (m), ``q <= 12``.

        Returns
        -------
        u
            A minimiser in ``[0, 1]`` (0 when ``r(0)`` lies in ``K``).
        dist2
            The minimum of ``δ(r(u))²``, m².

        Notes
        -----
        If ``r(0)`` lies in ``K`` the minimum is 0 at ``u = 0``. Otherwise a curve that
        enters ``K`` crosses its boundary, where the feature distance is 0, so the exterior
        formula (the minimum over features, module notes) is exact everywhere: each
        feature's squared distance is a polynomial ``f`` of degree ``2q`` in ``u`` and its
        restrictions polynomials ``g_j >= 0`` of degree ``q``. The real parts of the roots
        of every ``g_j`` in ``(0, 1)`` split ``[0, 1]``; on each piece where the ``g_j``
        hold at the midpoint, the minimum of ``f`` is at an end or at a root of ``f'``
        (``numpy.roots``). Every root's real part is a candidate: a spurious one costs an
        evaluation, a missed one would cost the minimum.
        """
        R = real_array("R", R, ndim=2)
        if R.shape[1] != self.dim or not 1 <= R.shape[0] <= MAX_CURVE_DEGREE + 1:
            raise FormsimError(
                "R",
                f"expected (q + 1, {self.dim}) coefficients with q <= {MAX_CURVE_DEGREE}, "
                f"got {R.shape}",
            )
        if np.all(self.A @ R[0] <= self.b):
            return 0.0, 0.0
        best_u, best = 0.0, np.inf
        one = np.zeros(R.shape[0])
        one[0] = 1.0
        for f, gs in self._feature_polynomials(R, one):
            u, val = _feature_min(f, gs)
            if val < best:
                best_u, best = u, val
        return float(best_u), float(max(best, 0.0))

    def _feature_polynomials(self, R: np.ndarray, one: np.ndarray):
        """Yield ``(f, [g_j])`` per feature: the squared distance ``f (2q + 1,)`` and the
        restrictions ``g_j (q + 1,) >= 0``, ascending coefficients in ``u``."""
        if len(self.faces):
            v0, e0, e1 = self._face_frames()
            for j in range(len(self.faces)):
                W = R.copy()
                W[0] -= v0[j]
                s = W @ self.normals[j]
                lam = self._barycentric(W[:, None, :], e0[j : j + 1], e1[j : j + 1])[:, 0]
                l1, l2 = lam[:, 1], lam[:, 2]
                yield np.convolve(s, s), [one - l1 - l2, l1, l2]
        for a_i, b_i in self.edges:
            a, e = self.vertices[a_i], self.vertices[b_i] - self.vertices[a_i]
            W = R.copy()
            W[0] -= a
            t = W @ e / (e @ e)
            P = W - t[:, None] * e[None]  # the component normal to the edge's line
            yield _norm2(P), [t, one - t]
        for v in self.vertices:
            W = R.copy()
            W[0] -= v
            yield _norm2(W), []


def _norm2(P: np.ndarray) -> np.ndarray:
    """``Σ_k P_k(u)²`` as coefficients ``(2q + 1,)`` for a vector polynomial ``P (q+1, d)``."""
    # np.convolve, not polymul: polymul trims trailing zeros, and the sum would broadcast.
    return sum(np.convolve(P[:, k], P[:, k]) for k in range(P.shape[1]))


def _roots01(c: np.ndarray) -> np.ndarray:
    """Real parts of the roots in ``(0, 1)`` of ``Σ c_k u^k``, every root's real part."""
    c = np.asarray(c, dtype=float)
    scale = np.abs(c).max() if c.size else 0.0
    # A leading coefficient lost to rounding would throw a huge spurious root into the
    # companion matrix; dropping it changes the polynomial by < 1e-14 scale on [0, 1].
    top = c.size - 1
    while top > 0 and abs(c[top]) <= 64 * np.finfo(float).eps * scale:
        top -= 1
    if top < 1:
        return np.zeros(0)
    r = np.roots(c[: top + 1][::-1]).real
    return r[(r > 0.0) & (r < 1.0)]


def _feature_min(f: np.ndarray, gs: list[np.ndarray]) -> tuple[float, float]:
    """``(u, f(u))`` minimising ``f`` on ``{u ∈ [0, 1] : g_j(u) >= -FEATURE_TOL}``;
    ``(0, inf)`` where that set has no interior."""
    cuts = np.unique(np.concatenate([[0.0, 1.0], *[_roots01(g) for g in gs]]))
    crit = _roots01(npoly.polyder(f)) if f.size > 1 else np.zeros(0)
    best_u, best = 0.0, np.inf
    for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
        mid = 0.5 * (lo + hi)
        if any(npoly.polyval(mid, g) < -FEATURE_TOL for g in gs):
            continue
        cand = np.concatenate([[lo, hi], crit[(crit >= lo) & (crit <= hi)]])
        vals = npoly.polyval(cand, f)
        j = int(np.argmin(vals))
        if vals[j] < best:
            best_u, best = float(cand[j]), float(vals[j])
    return best_u, best


def _point(key: str, value, i: int) -> np.ndarray:
    p = bounded(f"{key}[{i}]", real_array(f"{key}[{i}]", value, ndim=1))
    if p.size not in (2, 3):
        raise FormsimError(f"{key}[{i}]", f"needs 2 or 3 coordinates, got {p.size}")
    return p


def _names(dim: int) -> str:
    return ", ".join("xyz"[:dim])


class ShapePack(NamedTuple):
    """Shapes stacked into padded arrays, as :mod:`formsim.backends.shapes` reads them.

    Row ``k`` is shape ``k``; entries past its count are zero. ``d`` is the dimension.
    """

    kind: np.ndarray  #: (K,) int64, a :data:`KIND_CODES` value
    n_vertices: np.ndarray  #: (K,) int64
    vertices: np.ndarray  #: (K, Vmax, d) m
    n_edges: np.ndarray  #: (K,) int64
    edges: np.ndarray  #: (K, Emax, 2) int64 vertex indices
    n_faces: np.ndarray  #: (K,) int64
    faces: np.ndarray  #: (K, Fmax, 3) int64 vertex indices
    normals: np.ndarray  #: (K, Fmax, d) outward unit normals
    n_halfspaces: np.ndarray  #: (K,) int64
    A: np.ndarray  #: (K, Hmax, d) unit rows
    b: np.ndarray  #: (K, Hmax) m


def pack_shapes(shapes, d: int) -> ShapePack:
    """Stack shapes of dimension ``d`` into a :class:`ShapePack` (C-contiguous arrays,
    padded to the largest count, at least 1, so that no array is empty).

    Raises
    ------
    FormsimError
        If a shape is not a :class:`Shape` or not of dimension ``d``.
    """
    shapes = list(shapes)
    for k, s in enumerate(shapes):
        if not isinstance(s, Shape):
            raise FormsimError(f"shapes[{k}]", f"expected a Shape, got {describe(s)}")
        if s.dim != d:
            raise FormsimError(f"shapes[{k}]", f"is {s.dim}-D in a {d}-D pack; use {d}-D points")
    K = len(shapes)

    def width(rows):
        return max([1, *(len(r) for r in rows)])

    vm = width([s.vertices for s in shapes])
    em = width([s.edges for s in shapes])
    fm = width([s.faces for s in shapes])
    hm = width([s.A for s in shapes])
    out = ShapePack(
        kind=np.array([KIND_CODES[s.kind] for s in shapes], dtype=np.int64),
        n_vertices=np.array([len(s.vertices) for s in shapes], dtype=np.int64),
        vertices=np.zeros((K, vm, d)),
        n_edges=np.array([len(s.edges) for s in shapes], dtype=np.int64),
        edges=np.zeros((K, em, 2), dtype=np.int64),
        n_faces=np.array([len(s.faces) for s in shapes], dtype=np.int64),
        faces=np.zeros((K, fm, 3), dtype=np.int64),
        normals=np.zeros((K, fm, d)),
        n_halfspaces=np.array([len(s.A) for s in shapes], dtype=np.int64),
        A=np.zeros((K, hm, d)),
        b=np.zeros((K, hm)),
    )
    for k, s in enumerate(shapes):
        out.vertices[k, : len(s.vertices)] = s.vertices
        out.edges[k, : len(s.edges)] = s.edges
        out.faces[k, : len(s.faces)] = s.faces
        out.normals[k, : len(s.faces)] = s.normals
        out.A[k, : len(s.A)] = s.A
        out.b[k, : len(s.A)] = s.b
    return out
