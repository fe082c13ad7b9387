"""Dense registration by subdivision and normal projection (paper Sec. III-B).

Following Guskov et al. (normal meshes, SIGGRAPH 2000) and Golovinskiy et al. (2006): the base
triangulation over the landmarks is placed on the scan, then refined level by level. Each level
splits every triangle into four (one new vertex per edge, shared by both triangles of the edge);
each new vertex starts at the edge midpoint of the current (piecewise-linear, coarse) surface and
is moved along the interpolated vertex normal onto the raw scan: rays both ways, nearest hit
within half the edge length, on a triangle facing the same way. Where the scan has a hole or a
border no valid hit exists: the closest scan point is used if it is within the same bound and not
on a border edge (flag FALLBACK), else the vertex stays on the smooth coarse surface (flag OUTSIDE),
so holes are flagged instead of filled with points from the hole's rim.

Base points. A landmark within ``landmark_tolerance_mm`` of the scan is put on its closest scan
point; a landmark farther away (the synthetic database gives the exact position of landmarks the
scanner did not see, e.g. the Multi-PIE jaw contour on the far side of a turned head, 20-40 mm
from any scan surface) is kept where it is and flagged OUTSIDE: snapping it to the closest scan
point would put it on a different facial point at the scan's border, and every vertex subdivided
from it would then slide along the surface between scans of the same person. A derived point is
projected along the face's frontal axis; where that ray misses the scan (a cropped forehead) it is
flagged OUTSIDE instead of being moved toward a landmark until it lands on the scan (which made it a
different facial point in every scan).

Measured on a synthetic database (3 people x 7 expressions, ground-truth landmarks, level 4;
errors through the ICT correspondence): same-person correspondence mean 1.44 -> 0.69 mm, p95
5.6 -> 2.2 mm, vertices off by more than 15 mm 1.5 % -> 0 %; at the face sides (frontal design
position more than 50 mm from the midline) mean 7.4 -> 0.9 mm, p95 23 -> 2.6 mm. Across people
2.16 -> 1.31 mm. Coverage (on the scan in both scans of a pair) 0.91 -> 0.86: the vertices no
longer on the scan are the ones the scanner did not see. Also measured and not adopted (no gain,
within 0.02 mm): rejecting ray hits whose scan normal is more than 70 degrees from the
interpolated normal, starting new vertices on the PN-triangle (cubic) edge midpoint instead of the
flat one, a tighter bound (0.3 of the edge: -0.01 mm for 1 % less coverage).

An optional light tangential relaxation between levels (umbrella Laplacian with its normal part
removed, then back onto the scan by closest point, moves that flip a triangle undone; base points
and the mesh border fixed) evens out the spacing. It is off by default: measured on james and the
menpo3d template at level 4 the plain midpoint-and-project scheme has fewer fold-overs (3 and 72 vs
65 and 101 with 2 passes) and fewer sliver triangles (12 and 0 vs 120 and 159 below 5 % of the mean
area), because the subdivision parameter is already uniform inside each base triangle and the
closest-point reprojection slides vertices across creases. Fold-overs (fine triangles whose normal points against their base triangle's)
are counted and reported.

The topology (:func:`subdivide`) depends only on the base model and the number of levels, so every
scan registered with the same base and levels has the same faces array: vertex i is the same facial
point in all of them. It is built once per machine and kept in memory and in the layout cache
(:mod:`facereg.registration.layout_cache`), like the shared UV layout and its texel tables.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, lru_cache
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from facereg import geometry
from facereg.errors import LandmarkFitError, MeshQualityError
from facereg.registration.base import BaseModel, base_for_landmarks, load_base

#: Status flags (bits of ``Registration.status``). Exactly one of PROJECTED, FALLBACK, OUTSIDE is set.
PROJECTED = np.uint8(1)   # on the scan, reached by a ray along the normal
FALLBACK = np.uint8(2)    # on the scan, closest point (no valid ray hit)
OUTSIDE = np.uint8(4)     # no scan surface here (hole, border): left on the smooth coarse surface
BASE = np.uint8(8)        # a base point (landmark or derived point)
STATUS_NAMES = {"projected": PROJECTED, "fallback": FALLBACK, "outside": OUTSIDE, "base": BASE}

MAX_LEVELS = 7


class Topology(NamedTuple):
    """Shared connectivity of every registration made with one base model and level count.

    faces : (m, 3) int64
        Fine triangles; ``m = t * 4**levels``.
    face_parent : (m,) int64
        Base triangle each fine face lies in.
    vertex_parent_face : (n,) int64
        A base triangle containing each fine vertex.
    vertex_barycentric : (n, 3) float64
        Position of each fine vertex in that base triangle (the subdivision parameter).
    base_count : int
        The first `base_count` fine vertices are the base points, in the base model's order.
    vertex_edge : (n, 2) int64
        The two coarser vertices whose edge vertex i splits (-1 for base points).
    level_vertex_count : (levels + 1,) int64
        Vertices present after each level (level 0 = base points).
    levels : int
    base_name : str
    """

    faces: NDArray[np.int64]
    face_parent: NDArray[np.int64]
    vertex_parent_face: NDArray[np.int64]
    vertex_barycentric: NDArray[np.float64]
    base_count: int
    vertex_edge: NDArray[np.int64]
    level_vertex_count: NDArray[np.int64]
    levels: int
    base_name: str

    @property
    def vertex_count(self) -> int:
        return len(self.vertex_edge)

    def arrays(self) -> dict:
        """The arrays (and scalars as 0-d arrays) for ``np.savez``."""
        return {"faces": self.faces, "face_parent": self.face_parent,
                "vertex_parent_face": self.vertex_parent_face,
                "vertex_barycentric": self.vertex_barycentric, "base_count": np.int64(self.base_count),
                "vertex_edge": self.vertex_edge, "level_vertex_count": self.level_vertex_count,
                "levels": np.int64(self.levels), "base_name": np.str_(self.base_name)}

    @classmethod
    def from_arrays(cls, arrays) -> "Topology":
        return cls(np.asarray(arrays["faces"], dtype=np.int64),
                   np.asarray(arrays["face_parent"], dtype=np.int64),
                   np.asarray(arrays["vertex_parent_face"], dtype=np.int64),
                   np.asarray(arrays["vertex_barycentric"], dtype=np.float64),
                   int(arrays["base_count"]), np.asarray(arrays["vertex_edge"], dtype=np.int64),
                   np.asarray(arrays["level_vertex_count"], dtype=np.int64), int(arrays["levels"]),
                   str(arrays["base_name"]))


def _freeze(*arrays):
    for array in arrays:
        array.flags.writeable = False


_TOPOLOGY_NAMES = ("faces", "face_parent", "vertex_parent_face", "vertex_barycentric", "base_count",
                   "vertex_edge", "level_vertex_count", "levels", "base_name")


@lru_cache(maxsize=32)
def _subdivide_cached(triangles_bytes: bytes, base_count: int, levels: int, base_name: str) -> Topology:
    """The topology from memory, the disk cache (:mod:`~facereg.registration.layout_cache`) or built."""
    from facereg.registration.layout_cache import cached_layout, layout_key

    t = len(triangles_bytes) // 24

    def consistent(arrays) -> bool:
        n = len(arrays["vertex_edge"])
        return (arrays["faces"].shape == (t * 4 ** levels, 3) and int(arrays["levels"]) == levels
                and int(arrays["base_count"]) == base_count and str(arrays["base_name"]) == base_name
                and len(arrays["level_vertex_count"]) == levels + 1
                and int(arrays["level_vertex_count"][-1]) == n
                and arrays["vertex_barycentric"].shape == (n, 3) and len(arrays["vertex_parent_face"]) == n
                and len(arrays["face_parent"]) == len(arrays["faces"])
                and (n == 0 or int(arrays["faces"].max()) < n))

    key = layout_key("topology", triangles_bytes, base_count, levels, base_name)
    arrays = cached_layout(key, _TOPOLOGY_NAMES,
                           lambda: _build_topology(triangles_bytes, base_count, levels, base_name).arrays(),
                           check=consistent)
    topology = Topology.from_arrays(arrays)
    _freeze(topology.faces, topology.face_parent, topology.vertex_parent_face, topology.vertex_barycentric,
            topology.vertex_edge, topology.level_vertex_count)
    return topology


def _build_topology(triangles_bytes: bytes, base_count: int, levels: int, base_name: str) -> Topology:
    faces = np.frombuffer(triangles_bytes, dtype=np.int64).reshape(-1, 3).copy()
    t = len(faces)
    face_parent = np.arange(t, dtype=np.int64)
    corner_bary = np.broadcast_to(np.eye(3), (t, 3, 3)).copy()   # (m, corner, base barycentric)
    vertex_edge = np.full((base_count, 2), -1, dtype=np.int64)
    counts = [base_count]
    n = base_count
    for _ in range(levels):
        # One new vertex per unique edge, numbered in sorted-edge order: deterministic, and both
        # triangles of an edge get the same vertex, so the mesh stays connected.
        half_edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 3, 2), axis=2)
        edges, inverse = np.unique(half_edges.reshape(-1, 2), axis=0, return_inverse=True)
        mid = n + inverse.reshape(-1, 3)          # (m, 3): vertex on edge ab, bc, ca
        a, b, c = faces.T
        ab, bc, ca = mid.T
        faces = np.stack([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1),
                          np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)], axis=1).reshape(-1, 3)
        qa, qb, qc = corner_bary[:, 0], corner_bary[:, 1], corner_bary[:, 2]
        qab, qbc, qca = (qa + qb) / 2, (qb + qc) / 2, (qc + qa) / 2
        corner_bary = np.stack([np.stack([qa, qab, qca], 1), np.stack([qab, qb, qbc], 1),
                                np.stack([qca, qbc, qc], 1), np.stack([qab, qbc, qca], 1)],
                               axis=1).reshape(-1, 3, 3)
        face_parent = np.repeat(face_parent, 4)
        vertex_edge = np.vstack([vertex_edge, edges])
        n += len(edges)
        counts.append(n)
    first = np.full(n, -1, dtype=np.int64)
    _, position = np.unique(faces.ravel(), return_index=True)
    used = geometry.sorted_unique(faces)
    first[used] = position
    vertex_parent_face = np.where(first >= 0, face_parent[np.maximum(first, 0) // 3], -1)
    vertex_barycentric = np.where((first >= 0)[:, None],
                                  corner_bary[np.maximum(first, 0) // 3, np.maximum(first, 0) % 3], 0.0)
    level_vertex_count = np.array(counts, dtype=np.int64)
    _freeze(faces, face_parent, vertex_parent_face, vertex_barycentric, vertex_edge, level_vertex_count)
    return Topology(faces, face_parent, vertex_parent_face, vertex_barycentric, base_count,
                    vertex_edge, level_vertex_count, levels, base_name)


def subdivide(base: BaseModel | str, levels: int = 4) -> Topology:
    """Topology of `base` after `levels` 1-to-4 splits (identical for every scan).

    Parameters
    ----------
    base : BaseModel or str
        A base model or a name/path for :func:`~facereg.registration.base.load_base`.
    levels : int
        Number of subdivision levels, 0..7 (a base of ~130 triangles has ~34k faces at level 4).
    """
    base = load_base(base)
    if not 0 <= int(levels) <= MAX_LEVELS:
        raise ValueError(f"levels must be in [0, {MAX_LEVELS}], got {levels}")
    return _subdivide_cached(np.ascontiguousarray(base.triangles, dtype=np.int64).tobytes(),
                             base.point_count, int(levels), base.name)


@dataclass(frozen=True, eq=False)
class Registration:
    """A scan resampled in the shared topology.

    Attributes
    ----------
    vertices : (n, 3) float64
        Registered vertices in mm, in the scan's frame, in the shared order.
    faces : (m, 3) int64
        The shared faces (``topology.faces``).
    uv : (n, 2) float64 or None
        Texture coordinates into the scan's own texture (None if the scan has no UVs).
    status : (n,) uint8
        Flags :data:`PROJECTED` / :data:`FALLBACK` / :data:`OUTSIDE`, plus :data:`BASE`.
    topology : Topology
    scan_face : (n,) int64
        Scan triangle under each vertex (for OUTSIDE vertices: the closest one).
    scan_barycentric : (n, 3) float64
        Barycentric coordinates of each vertex's scan point in `scan_face`.
    fold_count : int
        Fine triangles whose normal points against their base triangle's normal.
    fold_mask : (m,) bool
        Those triangles.
    base : BaseModel
        The base model the topology subdivides (gives the shared UV layout).
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    uv: NDArray[np.float64] | None
    status: NDArray[np.uint8]
    topology: Topology
    scan_face: NDArray[np.int64]
    scan_barycentric: NDArray[np.float64]
    fold_count: int
    fold_mask: NDArray[np.bool_]
    base: BaseModel | None = None

    @property
    def vertex_count(self) -> int:
        return len(self.vertices)

    @property
    def on_scan_mask(self) -> NDArray[np.bool_]:
        """(n,) True for vertices on the scan surface (PROJECTED or FALLBACK)."""
        return (self.status & (PROJECTED | FALLBACK)) > 0

    @property
    def coverage(self) -> float:
        """Fraction of vertices on the scan surface."""
        return float(self.on_scan_mask.mean())

    def status_counts(self) -> dict[str, int]:
        return {name: int(((self.status & flag) > 0).sum()) for name, flag in STATUS_NAMES.items()}

    def to_mesh(self, scan=None, *, uv_mode: str = "baked", texture_size: int = 1024):
        """A FaceMesh in the shared topology carrying the scan's photo.

        uv_mode 'baked' (default): the shared UV layout (identical for every scan) with the scan's
        colour baked into it (:mod:`facereg.registration.texture`); 'scan': per-vertex UVs into the
        scan's own texture (exact inside one atlas chart, smeared where a face crosses a chart seam).
        """
        from facereg.mesh import FaceMesh
        from facereg.registration.base import load_base
        from facereg.registration.texture import bake_texture, shared_uv

        name = f"registered {getattr(scan, 'name', '')}".strip()
        if uv_mode not in ("baked", "scan"):
            raise ValueError(f"uv_mode must be 'baked' or 'scan', got {uv_mode!r}")
        if scan is None or not scan.has_real_color:
            return FaceMesh(self.vertices, self.faces, name=name)
        if uv_mode == "baked":
            uv = shared_uv(self.base or load_base(self.topology.base_name), self.topology)
            texture = bake_texture(self.vertices, self.faces, uv, scan, size=texture_size, scan_face=self.scan_face,
                                   scan_barycentric=self.scan_barycentric, on_scan=self.on_scan_mask)
            return FaceMesh(self.vertices, self.faces, uv=uv, face_uv=self.faces, texture=texture, name=name)
        if self.uv is None or scan.texture is None:
            return FaceMesh(self.vertices, self.faces, name=name)
        return FaceMesh(self.vertices, self.faces, uv=np.nan_to_num(self.uv), face_uv=self.faces,
                        texture=scan.texture, name=name, texture_name=scan.texture_name)


class _Projection(NamedTuple):
    points: NDArray[np.float64]
    face: NDArray[np.int64]
    barycentric: NDArray[np.float64]
    status: NDArray[np.uint8]


class _ScanIndex:
    """Per-scan data the projection needs: face normals (outward sign), border tests; each made for
    the triangles a query reaches, from the mesh's shared caches."""

    def __init__(self, mesh):
        self.mesh = mesh
        self.sign = 1.0

    @cached_property
    def _boundary(self) -> tuple[NDArray[np.int64], NDArray[np.bool_]]:
        """Sorted keys ``low * n + high`` of the scan's boundary edges, and its boundary-vertex mask
        (the mesh's shared :attr:`~facereg.mesh.FaceMesh.boundary_edges` and
        :attr:`~facereg.mesh.FaceMesh.boundary_vertex_mask`, which the lip seam uses too)."""
        mesh = self.mesh
        boundary = mesh.boundary_edges
        keys = boundary[:, 0] * mesh.vertex_count + boundary[:, 1]   # sorted (lexicographic pairs, high < n)
        return keys, mesh.boundary_vertex_mask

    def face_normals(self, face: NDArray) -> NDArray[np.float64]:
        """(k, 3) unit normals of scan triangles `face` (k,): the mesh's own when it has them, else
        made for these triangles only (row by row the same bits; registration needs the normals
        of the triangles its rays hit, a few percent of a scan's)."""
        if "face_normals" in self.mesh.__dict__:
            return self.mesh.face_normals[face]
        return geometry.face_normals(self.mesh.vertices, self.mesh.faces[face])

    def on_border(self, face: NDArray, barycentric: NDArray, *, tol: float = 1e-6) -> NDArray[np.bool_]:
        """Points (scan face + barycentric) on a boundary edge or at a boundary vertex.

        A closest point beyond a jagged border often lands on a border *vertex* through a face
        whose own edges there are interior; that is the border too (else the closest-point
        fallback slides vertices along the scan's rim).
        """
        # Looked up for the queried faces only. border[j, k]: the edge opposite corner k of face j
        # (bc, ca, ab for corners a, b, c) is a boundary edge (used by one face only).
        corners = self.mesh.faces[np.asarray(face, dtype=np.int64)]
        keys, boundary_vertex = self._boundary
        n = self.mesh.vertex_count
        second, third = corners[:, [1, 2, 0]], corners[:, [2, 0, 1]]
        query = np.minimum(second, third) * n + np.maximum(second, third)
        at = np.minimum(np.searchsorted(keys, query), max(len(keys) - 1, 0))
        border = keys[at] == query if len(keys) else np.zeros(query.shape, dtype=bool)
        # border_vertex[j, k]: corner k of face j lies on a boundary edge of any face.
        border_vertex = boundary_vertex[corners]
        on_edge = np.any(border & (barycentric <= tol), axis=1)
        at_vertex = np.any(border_vertex & (barycentric >= 1.0 - tol), axis=1)
        return on_edge | at_vertex


def _project(scan: _ScanIndex, points: NDArray, normals: NDArray, bound: NDArray) -> _Projection:
    """Move `points` along `normals` onto the scan (nearest valid hit within `bound`)."""
    mesh = scan.mesh
    k = len(points)
    eps = 1e-4 * bound + 1e-6
    best = np.full(k, np.inf)
    hit_points = np.array(points, dtype=np.float64)
    hit_face = np.full(k, -1, dtype=np.int64)
    for direction in (1.0, -1.0):
        # Start a hair behind the point so a point already on the surface hits at distance ~0.
        rays = mesh.cast_rays(points - direction * eps[:, None] * normals, direction * normals)
        distance = rays.distance_mm - eps
        facing = np.zeros(k, dtype=bool)
        facing[rays.hit] = np.einsum("ij,ij->i", scan.sign * scan.face_normals(rays.face_index[rays.hit]),
                                     normals[rays.hit]) > 0.0
        better = rays.hit & facing & (distance <= bound) & (distance < best)
        best[better] = distance[better]
        hit_points[better] = rays.points[better]
        hit_face[better] = rays.face_index[better]
    status = np.where(hit_face >= 0, PROJECTED, OUTSIDE).astype(np.uint8)
    barycentric = np.zeros((k, 3))
    hit = hit_face >= 0
    if hit.any():
        bary = geometry.barycentric_coordinates(hit_points[hit], mesh.vertices[mesh.faces[hit_face[hit]]])
        bary = np.clip(bary, 0.0, 1.0)
        barycentric[hit] = bary / bary.sum(axis=1, keepdims=True)
    miss = ~hit
    if miss.any():
        closest = mesh.closest_points(points[miss])
        accept = (closest.distance_mm <= bound[miss]) & ~scan.on_border(closest.face_index,
                                                                          closest.barycentric)
        index = np.flatnonzero(miss)
        hit_face[index] = closest.face_index
        barycentric[index] = closest.barycentric
        hit_points[index[accept]] = closest.points[accept]
        status[index[accept]] = FALLBACK
    return _Projection(hit_points, hit_face, barycentric, status)


def _frontal_projection(scan: _ScanIndex, landmarks, base_points, derived, vertices, face, bary, status):
    """Put derived base points on the scan along the face's frontal axis (in place).

    A derived point is defined by its position across the face; its depth (an affine combination
    of landmarks lies inside or in front of the surface) is meaningless, so it is projected
    orthographically from the front: the first scan surface met by a ray coming from in front of
    the face along -z of :func:`~facereg.registration.rigid.face_frame`. A point whose ray misses
    is flagged OUTSIDE and keeps its position across the face, at the depth of the scan around it
    (over a hole) or beside it (beyond the border; :func:`_hole_depth`). Moving it to the depth of
    the other derived points instead gave 0.4 % more coverage but a worse side p95, 2.6 -> 4.0 mm
    same-person. A ray whose first hit lies more than :data:`FRONTAL_BEHIND_MM` behind the point
    passed beside the face (a chin point of a shoulders scan, on the chest 70-90 mm behind, and the
    base triangles between it and the jaw turned over: 35 fold-overs): the point takes its closest
    scan point (flagged FALLBACK) when that is nearer than the same distance.
    """
    from facereg.registration.rigid import FRAME_LANDMARKS, face_frame

    if not all(n in landmarks.names for n in FRAME_LANDMARKS):
        return
    frontal = face_frame(landmarks)[2, :3]
    index = np.flatnonzero(derived)
    extent = float(np.ptp(scan.mesh.vertices, axis=0).max()) + 1.0
    rays = scan.mesh.cast_rays(base_points[index] + extent * frontal, np.broadcast_to(-frontal, (len(index), 3)))
    facing = np.zeros(len(index), dtype=bool)
    facing[rays.hit] = (scan.sign * scan.face_normals(rays.face_index[rays.hit])) @ frontal > 0.0
    ok = rays.hit & facing
    # a ray that passed beside the face (under the chin) and met the chest or a shoulder far behind
    behind = np.zeros(len(index), dtype=bool)
    behind[ok] = (rays.points[ok] - base_points[index[ok]]) @ frontal < -FRONTAL_BEHIND_MM
    if behind.any():
        closest = scan.mesh.closest_points(base_points[index[behind]])
        near = closest.distance_mm <= FRONTAL_BEHIND_MM
        at = index[behind][near]
        vertices[at], face[at], bary[at] = closest.points[near], closest.face_index[near], closest.barycentric[near]
        status[at] = FALLBACK
        ok &= ~behind
        behind[behind] = near
    missed = index[~ok & ~behind]
    vertices[missed] = _hole_depth(scan, base_points[missed], frontal, extent)
    status[missed] = OUTSIDE
    index = index[ok]
    vertices[index] = rays.points[ok]
    face[index] = rays.face_index[ok]
    triangles = scan.mesh.vertices[scan.mesh.faces[face[index]]]
    b = np.clip(geometry.barycentric_coordinates(vertices[index], triangles), 0.0, 1.0)
    bary[index] = b / b.sum(axis=1, keepdims=True)
    status[index] = PROJECTED


#: A derived point whose frontal ray first meets the scan farther than this behind it (mm) takes its
#: closest scan point instead, if that is as near: the ray passed beside the face (below a chin on a
#: shoulders scan) and hit the chest. Measured over the 204 registered scans of the 210 database
#: (bench/batch210.py): the hit lies from 3 mm behind to 50 mm in front of the derived point, except
#: for 5 points with ground-truth landmarks and 5 with automatic ones (chin_right / chin_left, one
#: forehead and one low-cheek point) 67-146 mm behind, whose closest scan point is 1-11 mm away.
FRONTAL_BEHIND_MM = 20.0
#: Ring radii (mm) tried around a derived point whose frontal ray falls into a hole of the scan.
HOLE_RING_MM = (3.0, 6.0, 10.0, 15.0)


def _hole_depth(scan: _ScanIndex, points: NDArray, frontal: NDArray, extent: float, *,
                directions: int = 8) -> NDArray[np.float64]:
    """(k, 3) `points` moved along `frontal` to the depth of the scan around them, where it surrounds them.

    A derived point whose frontal ray misses lies over a hole of the scan (a glossy patch the
    scanner lost) or beyond its border (a cropped forehead). Over a hole, its affine depth can be
    10-20 mm off the surface around it (measured: 17 mm on a forehead hole), and the fine vertices
    between it and its on-scan neighbours then fold into a crack. So frontal rays are cast on rings
    around the point (:data:`HOLE_RING_MM`, smallest first); on the first ring whose hits surround
    the point (a facing hit in every quarter and in at least three quarters of the directions) the
    point takes their mean depth. Beyond a border (a forehead row above a scan cut at the
    hairline) no ring surrounds it: it takes the mean depth of the hits of the smallest ring that
    has any, the scan next to it. Left at its affine depth it lay 20-40 mm behind the surface (the
    frontal axis is tilted up 20-35 degrees from the face's, so a forehead row ray exits above a
    cut scan), and the registration's forehead edge was notched and torn there (the menpo3d
    template: 5 of 11 forehead points, 28 fold-overs, coverage 0.956; with the depth beside the
    border 4 fold-overs, coverage 0.986). Its position across the face (the facial point it
    stands for) is unchanged. The point stays flagged OUTSIDE either way: it is not on the scan.
    """
    points = np.array(points, dtype=np.float64)
    if not len(points):
        return points
    helper = np.eye(3)[int(np.argmin(np.abs(frontal)))]
    u = geometry.normalize_rows(np.cross(frontal, helper)[None])[0]
    v = np.cross(frontal, u)
    angles = 2.0 * np.pi * np.arange(directions) / directions
    ring = np.cos(angles)[:, None] * u + np.sin(angles)[:, None] * v            # (d, 3)
    quarter = (np.arange(directions) * 4) // directions
    pending = np.ones(len(points), dtype=bool)

    def ring_hits(radius: float, index: NDArray) -> tuple[NDArray, NDArray]:
        """(k, d) facing hits of the frontal rays on the ring around points[index]; (k,) their mean depth."""
        origins = (points[index, None, :] + radius * ring[None] + extent * frontal).reshape(-1, 3)
        rays = scan.mesh.cast_rays(origins, np.broadcast_to(-frontal, origins.shape))
        facing = np.zeros(len(origins), dtype=bool)
        facing[rays.hit] = (scan.sign * scan.face_normals(rays.face_index[rays.hit])) @ frontal > 0.0
        good = (rays.hit & facing).reshape(len(index), directions)
        depth = np.where(good, (np.nan_to_num(rays.points) @ frontal).reshape(len(index), directions), 0.0)
        return good, depth.sum(axis=1) / np.maximum(good.sum(axis=1), 1)

    # Beyond a border no ring surrounds the point: then the hits of the smallest ring that has
    # any (they lie on the scan's side of the border) give the depth.
    for surrounded in (True, False):
        for radius in HOLE_RING_MM:
            index = np.flatnonzero(pending)
            if not len(index):
                break
            good, mean_depth = ring_hits(radius, index)
            if surrounded:
                quarters = np.stack([good[:, quarter == q].any(axis=1) for q in range(4)], axis=1)
                take = quarters.all(axis=1) & (good.sum(axis=1) >= (3 * directions) // 4)
            else:
                take = good.any(axis=1)
            chosen = index[take]
            points[chosen] += (mean_depth[take] - points[chosen] @ frontal)[:, None] * frontal
            pending[chosen] = False
    return points


def _umbrella(faces: NDArray, n: int) -> tuple["scipy.sparse.csr_matrix", NDArray[np.bool_]]:
    import scipy.sparse

    adjacency = geometry.vertex_adjacency(faces, n)
    adjacency.data[:] = 1.0
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    umbrella = scipy.sparse.diags(1.0 / np.maximum(degree, 1.0)) @ adjacency
    border = np.zeros(n, dtype=bool)
    border[geometry.boundary_edges(faces).ravel()] = True
    return umbrella.tocsr(), border


def register(mesh, landmarks, *, base: BaseModel | str | None = None, levels: int = 4,
             relax_iterations: int = 0, relax_step: float = 0.3, max_offset: float = 0.5,
             landmark_tolerance_mm: float = 2.0, repair_folds: bool = True,
             close_seam: bool = True, eye_proxy: bool = True, untangle_base: bool = True,
             fill_holes: bool = True) -> Registration:
    """Register a scan into the shared topology of `base` subdivided `levels` times.

    Parameters
    ----------
    mesh : FaceMesh
        The raw scan (mm).
    landmarks : Landmarks
        Landmarks on the scan (mm, same frame), containing every name the base model needs.
    base : BaseModel or str, optional
        Base model or its name/path; default: ibug68 when the 68 landmarks are there, else facereg48.
    levels : int
        Subdivision levels (4 gives ~34k faces with the ibug68 base).
    relax_iterations : int
        Tangential relaxation passes after each level (default 0: off, see the module notes).
    relax_step : float
        Fraction of the tangential umbrella vector moved per pass.
    max_offset : float
        Largest projection distance as a fraction of the length of the edge being split (base
        points: of their mean base edge length).
    landmark_tolerance_mm : float
        A landmark within this distance of the scan is put on its closest scan point; a landmark
        farther away is not on the scan (not seen by the scanner) and is kept in place, flagged
        OUTSIDE (see the module notes).
    repair_folds : bool
        Untangle fold-overs by local relaxation kept on the scan
        (:func:`facereg.registration.quality.untangle`; default on).
    close_seam : bool
        Close the lip seam where the lips touch (:func:`facereg.registration.mouth.close_lip_seam`;
        default on; bases without an inner lip contour are unaffected).
    fill_holes : bool
        Put the vertices the scan does not reach (holes, unseen parts) on the smoothest surface
        through the others (:func:`facereg.registration.interior.fill_unseen`; default on; they
        stay flagged OUTSIDE). With `repair_folds` too, those of them in triangles still folded
        then move toward the flat base surface until the folds open
        (:func:`facereg.registration.interior.unfold_unseen`), and what is still folded there (and
        in the eyeball proxy) is solved open (:func:`facereg.registration.interior.untangle_unseen`);
        last, what is still folded on the scan is solved open along the scan
        (:func:`facereg.registration.interior.untangle_on_scan`; also with `fill_holes` off).
    eye_proxy : bool
        Put eye-region vertices the scan does not reach (holes at the eyes) on a proxy eyeball
        (:func:`facereg.registration.interior.eyeball_proxy`; default on).
    untangle_base : bool
        Move a base point that turns a base triangle over (a misplaced automatic landmark) into the
        kernel of its base fan before subdividing (:func:`_untangle_base`; default on; no effect
        when no base triangle is turned, as with ground-truth landmarks).

    Returns
    -------
    Registration
    """
    base = base_for_landmarks(landmarks) if base is None else load_base(base)
    if mesh.face_count == 0:
        raise MeshQualityError("the scan has no triangles; registration needs a surface")
    topology = subdivide(base, levels)
    scan = _ScanIndex(mesh)
    b = base.point_count
    base_points = base.point_positions(landmarks)
    if not np.all(np.isfinite(base_points)):
        raise LandmarkFitError("landmark positions contain NaN or inf")
    base_faces = base.triangles
    # Orient the scan: the base triangles are CCW seen from the front, so compare the scan's
    # normals at the landmarks with the base normals and flip the scan's sign if most disagree.
    base_normals = geometry.vertex_normals(base_points, base_faces)
    edge_index = geometry.unique_edges(base_faces)
    edge_length = np.linalg.norm(base_points[edge_index[:, 0]] - base_points[edge_index[:, 1]], axis=1)
    incident = np.bincount(edge_index.ravel(), weights=np.repeat(edge_length, 2), minlength=b)
    valence = np.bincount(edge_index.ravel(), minlength=b)
    base_bound = max_offset * incident / np.maximum(valence, 1)
    closest = mesh.closest_points(base_points)
    landmark_mask = ~base.derived_mask
    near = landmark_mask & (closest.distance_mm <= landmark_tolerance_mm)
    use = near if near.any() else np.ones(b, dtype=bool)
    agreement = np.einsum("ij,ij->i", scan.face_normals(closest.face_index[use]), base_normals[use])
    scan.sign = 1.0 if agreement.sum() >= 0 else -1.0

    projection = _project(scan, base_points, base_normals, base_bound)
    vertices = projection.points
    face, bary, status = projection.face, projection.barycentric, projection.status
    derived = base.derived_mask
    if derived.any():
        _frontal_projection(scan, landmarks, base_points, derived, vertices, face, bary, status)
    # Landmarks on the scan sit at their closest scan point; landmarks the scan does not reach stay
    # where they are (their facial point is not on this scan), flagged OUTSIDE.
    far = landmark_mask & ~near
    vertices[near] = closest.points[near]
    face[near], bary[near], status[near] = closest.face_index[near], closest.barycentric[near], PROJECTED
    vertices[far] = base_points[far]
    face[far], bary[far], status[far] = closest.face_index[far], closest.barycentric[far], OUTSIDE
    if untangle_base:
        _untangle_base(scan, base, vertices, face, bary, status, base_bound)
    fixed = np.ones(b, dtype=bool)

    for level in range(1, levels + 1):
        coarse = subdivide(base, level - 1).faces
        normals = geometry.vertex_normals(vertices, coarse)
        start, stop = topology.level_vertex_count[level - 1], topology.level_vertex_count[level]
        ends = topology.vertex_edge[start:stop]
        a, c = vertices[ends[:, 0]], vertices[ends[:, 1]]
        midpoint = 0.5 * (a + c)
        direction = geometry.normalize_rows(normals[ends[:, 0]] + normals[ends[:, 1]])
        bound = max_offset * np.linalg.norm(a - c, axis=1)
        step = _project(scan, midpoint, direction, bound)
        vertices = np.vstack([vertices, step.points])
        face = np.concatenate([face, step.face])
        bary = np.vstack([bary, step.barycentric])
        status = np.concatenate([status, step.status])
        fixed = np.concatenate([fixed, np.zeros(len(step.points), dtype=bool)])
        if relax_iterations:
            vertices, face, bary = _relax(scan, vertices, face, bary, status, fixed,
                                          subdivide(base, level).faces, relax_iterations, relax_step)

    if eye_proxy:
        from facereg.registration.interior import eyeball_proxy

        before_proxy = vertices
        vertices = eyeball_proxy(vertices, status, base, topology, outside_flag=OUTSIDE)
        on_eyeball = np.any(vertices != before_proxy, axis=1)
    else:
        on_eyeball = np.zeros(len(vertices), dtype=bool)
    seam = np.zeros(len(vertices), dtype=bool)
    tied = paths = None
    if close_seam:
        from facereg.registration.mouth import close_lip_seam, lip_seam_paths

        paths = lip_seam_paths(base, topology.faces)
        if paths is not None:
            before = vertices
            vertices, face, bary, status = close_lip_seam(mesh, vertices, face, bary, status, paths, base_count=b,
                                                          projected_flag=PROJECTED, outside_flag=OUTSIDE,
                                                          faces=topology.faces)
            seam = np.any(vertices != before, axis=1)
            tied = np.stack(paths, axis=1)
            # every pair that meets (pulled together, or already one point) moves as one point
            tied = tied[np.all(vertices[tied[:, 0]] == vertices[tied[:, 1]], axis=1) & (tied[:, 0] != tied[:, 1])]
            seam[tied.ravel()] = False   # closed pairs move together; partly pulled ones stay
    from facereg.registration.quality import fold_reference_normals

    # the base points no longer move: one fold reference per fine triangle for the stages below
    reference = fold_reference_normals(vertices[:b], base_faces,
                                       candidates=base.region_mask("lips"))[topology.face_parent]
    stretches = None
    if paths is not None:
        from facereg.registration.mouth import corner_stretches

        stretches = corner_stretches(base, topology.faces)
    def folded_against_reference(points):
        return np.einsum("ij,ij->i", geometry.face_normals_unnormalized(points, topology.faces), reference) < 0

    closed = (vertices, face, bary, status)
    folded_before = folded_against_reference(vertices)
    skip: tuple[int, ...] = ()
    while True:
        vertices, face, bary, status = closed
        held_seam, bands = seam, []
        if stretches is not None:   # the slivers of opening beside a closed seam's ends
            from facereg.registration.mouth import close_corner_slivers

            (vertices, face, bary, status), laid, bands = close_corner_slivers(
                mesh, vertices, face, bary, status, stretches, topology.faces, base_count=b,
                projected_flag=PROJECTED, skip=skip)
            held_seam = seam | laid
        vertices, face, bary, status = _repair_and_fill(
            scan, mesh, (vertices, face, bary, status), topology, base_faces, base, reference, b,
            seam=held_seam, tied=tied, paths=paths, on_eyeball=on_eyeball, max_offset=max_offset,
            repair_folds=repair_folds, fill_holes=fill_holes)
        # a corner whose laying leaves a fold there after the repair stays open (registered again)
        fold_mask = folded_against_reference(vertices)
        worse = tuple(k for k, around in bands if (fold_mask & ~folded_before)[around].any())
        if not worse:
            break
        skip += worse
    status = status | np.where(np.arange(len(status)) < b, BASE, 0).astype(np.uint8)
    uv = None
    if mesh.uv is not None:
        uv = np.einsum("kj,kjd->kd", bary, mesh.uv[mesh.face_uv[face]])
    _freeze(vertices, status, face, bary, fold_mask, *((uv,) if uv is not None else ()))
    return Registration(vertices, topology.faces, uv, status, topology, face, bary,
                        int(fold_mask.sum()), fold_mask, base)


def _repair_and_fill(scan, mesh, arrays, topology, base_faces, base, reference, b, *, seam, tied, paths,
                     on_eyeball, max_offset, repair_folds, fill_holes):
    """The fold-over repair (seam vertices held, closed pairs tied) and the fill of unseen vertices."""
    vertices, face, bary, status = arrays
    if repair_folds:
        from facereg.registration.quality import untangle

        held = (vertices, face, bary, status)
        vertices, face, bary, status = untangle(scan, vertices, face, bary, status, topology, base_faces,
                                                max_offset=max_offset, fixed=seam, tied=tied,
                                                kernel_fixed=np.zeros(len(vertices), dtype=bool),
                                                standing=base.region_mask("lips"))
        if tied is not None and seam.any():   # partly pulled seam pairs the repair moved apart go back
            from facereg.registration.mouth import hold_partial_pairs

            pairs = np.stack(paths, axis=1)
            vertices, face, bary, status = hold_partial_pairs(mesh, (vertices, face, bary, status), held,
                                                              pairs[seam[pairs].all(axis=1)], topology.faces,
                                                              reference)
    if fill_holes:
        from facereg.registration.interior import fill_unseen

        unseen = ((status & OUTSIDE) > 0) & (np.arange(len(status)) >= b) & ~on_eyeball & ~seam
        if tied is not None:
            unseen[tied.ravel()] = False
        vertices = fill_unseen(vertices, topology.faces, unseen, reference=reference)
        if repair_folds:
            from facereg.registration.interior import unfold_unseen, untangle_unseen

            flat = np.einsum("nj,njd->nd", topology.vertex_barycentric,
                             vertices[:b][np.asarray(base_faces)[topology.vertex_parent_face]])
            vertices = unfold_unseen(vertices, topology.faces, unseen, reference=reference, flat=flat)
            # the eyeball proxy's vertices still off the scan may move too: the folds of an unseen eye open there
            loose = unseen | (on_eyeball & ((status & OUTSIDE) > 0) & ~seam)
            loose[:b] = False
            if tied is not None:
                loose[tied.ravel()] = False
            vertices = untangle_unseen(vertices, topology.faces, loose, reference=reference)
    if repair_folds:
        from facereg.registration.interior import release_folds_off_scan, untangle_on_scan

        free = (np.arange(len(vertices)) >= b) & ~seam   # border vertices too: the mouth corners fold there
        if tied is not None:
            free[tied.ravel()] = False
        vertices, face, bary = untangle_on_scan(mesh, vertices, topology.faces, free, reference=reference,
                                                on_scan=(status & OUTSIDE) == 0, scan_face=face,
                                                scan_barycentric=bary)
        vertices, face, bary, status = release_folds_off_scan(mesh, vertices, topology.faces, free,
                                                              reference=reference, status=status, scan_face=face,
                                                              scan_barycentric=bary, outside_flag=OUTSIDE)
    return vertices, face, bary, status


#: A base triangle whose normal is farther than this from the mean vertex normal of its corners
#: (cosine below) counts as turned by a misplaced landmark (:func:`_untangle_base`). Ground-truth
#: landmarks on 65 synthetic scans of all framings: smallest cosine 0.44 (lips excepted).
TURNED_BASE_COS = 0.4
#: Fractions of the way to its fan's kernel centre tried for a base point that turns triangles over.
MOVE_FRACTIONS = np.linspace(0.1, 1.0, 10)
#: Among the moves that leave the fewest turned triangles, the one leaving the fewest steeper than this
#: (cosine) is taken, then the shortest.
STEEP_BASE_COS = 0.8
#: Longest move of a landmark by :func:`_untangle_base` (mm; the misplaced automatic landmarks seen
#: were 6-19 mm off). A derived point (a construction, on profile scans tens of mm off) may move farther.
MAX_LANDMARK_MOVE_MM = 20.0


def _base_cosine(points: NDArray, triangles: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(t,) cosine between each base triangle's normal and the mean vertex normal of its corners,
    and (t, 3) that mean (unit)."""
    reference = geometry.normalize_rows(geometry.vertex_normals(points, triangles)[triangles].sum(axis=1))
    return np.einsum("ij,ij->i", geometry.face_normals(points, triangles), reference), reference


def _turned_base(points: NDArray, triangles: NDArray) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """(t,) base triangles turned away from their neighbours (cosine below :data:`TURNED_BASE_COS`,
    :func:`_base_cosine`), and (t, 3) the reference normals."""
    cosine, reference = _base_cosine(points, triangles)
    return cosine < TURNED_BASE_COS, reference


def _untangle_base(scan: _ScanIndex, base: BaseModel, vertices: NDArray, face: NDArray, bary: NDArray,
                   status: NDArray, bound: NDArray, *, rounds: int = 6) -> None:
    """Move base points that turn a base triangle over toward the kernel of their base fan (in place).

    A base triangle turned away from its neighbours (its normal more than 66 degrees from the mean
    vertex normal of its corners, :data:`TURNED_BASE_COS`) means a misplaced landmark: an automatic
    landmark the scanner did not see (the far nostril of a profile scan, 6-19 mm off) put on the
    wrong side of its neighbours. Every fine triangle subdivided from it then lies on the scan
    turned against it, a fold-over no repair can open (the base points never move). Not seen with
    ground-truth landmarks (65 scans of all framings: smallest cosine 0.44, lips excepted), except
    where derived points projected on a profile scan turn one (3 of those scans). Greedily, one
    corner of a turned triangle moves per round: each is tried at :data:`MOVE_FRACTIONS` of the way
    to the Chebyshev centre of its fan's kernel
    (:func:`facereg.registration.quality._fan_kernel_centre`, reference normals as above); the trial
    leaving the fewest turned triangles, then the fewest steeper than :data:`STEEP_BASE_COS`, then a
    derived point before a landmark, then the shortest move, is taken (a landmark moves at most
    :data:`MAX_LANDMARK_MOVE_MM`). The point goes back onto the scan along the reference normal (the
    projection rule, its base bound) if that keeps its fan right; else it stays there flagged
    OUTSIDE. Lip triangles are left alone (the thin mouth-corner triangles turn with correct
    landmarks too).

    Measured on 65 scans of the 210-scan synthetic database (the 25 worst of bench/batch210.py and 5
    more per framing, plus the people's neutrals; automatic landmarks as `facereg batch --landmarks
    auto`): fold-overs per scan mean 55.2 -> 23.8, profile framing 130.9 -> 46.2 (max 474 -> 189),
    same-person correspondence 2.50 -> 2.49 mm, coverage 0.786 -> 0.786; with their ground-truth
    landmarks 7.46 -> 6.74 (3 profile scans change: 47 -> 7, 15 -> 11, 13 -> 10), 0.978 -> 0.980 mm.
    Moving all the way to the kernel centre (up to 105 mm) gave 28.7; without the cap on landmark
    moves ground-truth jaw landmarks moved 30 mm. Also measured and not adopted: filling the OUTSIDE
    fine vertices smoothly before the repair (the base surface plus a harmonic offset held by the
    on-scan vertices and base points; or the base surface alone, with the wider release below), from
    the first version's 28.7: 32.3, or 25.3 with
    coverage 0.786 -> 0.781, because the folds left off the scan are pinned between misplaced
    OUTSIDE base points (the carried far jaw contour) and the scan, and a fill held by both
    reproduces them; and letting the release stage grow a patch by 6 then 10 rings: 28.7 -> 27.0
    with 0.4 % less coverage.
    """
    from facereg.registration.quality import _fan_kernel_centre, _fan_margin

    b = base.point_count
    triangles = np.asarray(base.triangles, dtype=np.int64)
    considered = np.array(base.regions) != "lips"
    derived = base.derived_mask
    points = vertices[:b]
    for _ in range(rounds):
        turned, reference = _turned_base(points, triangles)
        turned &= considered
        count = int(turned.sum())
        if not count:
            return
        best = None
        for vertex in np.unique(triangles[turned]).tolist():
            fan = np.flatnonzero((triangles == vertex).any(axis=1))
            found = _fan_kernel_centre(points, triangles, np.array([vertex]), fan, reference, force=True)
            if found is None:
                continue
            # the shortest step toward the centre that leaves the fewest turned triangles
            for fraction in MOVE_FRACTIONS:
                trial = points.copy()
                trial[vertex] = points[vertex] + fraction * (found[0] - points[vertex])
                cosine = _base_cosine(trial, triangles)[0][considered]
                left = int((cosine < TURNED_BASE_COS).sum())
                distance = fraction * float(np.linalg.norm(found[0] - points[vertex]))
                key = (left, int((cosine < STEEP_BASE_COS).sum()), not derived[vertex], distance)
                allowed = derived[vertex] or distance <= MAX_LANDMARK_MOVE_MM
                if left < count and allowed and (best is None or key < best[0]):
                    best = (key, vertex, trial[vertex], found)
        if best is None:
            return
        _, vertex, centre, (_, normal, _, (a, c, fan_normal)) = best
        projection = _project(scan, centre[None], normal[None], bound[vertex:vertex + 1])
        if projection.status[0] != OUTSIDE and (_fan_margin(projection.points[0], a, c, fan_normal) > 0).all():
            points[vertex], face[vertex] = projection.points[0], projection.face[0]
            bary[vertex], status[vertex] = projection.barycentric[0], projection.status[0]
        else:
            closest = scan.mesh.closest_points(centre[None])
            points[vertex], face[vertex], bary[vertex] = centre, closest.face_index[0], closest.barycentric[0]
            status[vertex] = OUTSIDE


def _relax(scan: _ScanIndex, vertices, face, bary, status, fixed, faces, iterations: int, step: float):
    """Tangential umbrella smoothing of the free vertices, kept on the scan by closest point.

    A move that would turn a triangle by more than 90 degrees (a fold-over) is undone for the
    vertices of that triangle, so relaxation only ever evens out spacing.
    """
    n = len(vertices)
    umbrella, border = _umbrella(faces, n)
    free = ~fixed & ~border
    on_scan = free & (status != OUTSIDE)
    vertices = vertices.copy()
    face, bary = face.copy(), bary.copy()
    for _ in range(iterations):
        before = geometry.face_normals_unnormalized(vertices, faces)
        normals = geometry.vertex_normals(vertices, faces)
        delta = umbrella @ vertices - vertices
        delta -= np.einsum("ij,ij->i", delta, normals)[:, None] * normals
        moved = vertices.copy()
        moved[free] += step * delta[free]
        moved_face, moved_bary = face.copy(), bary.copy()
        if on_scan.any():
            closest = scan.mesh.closest_points(moved[on_scan])
            moved[on_scan] = closest.points
            moved_face[on_scan] = closest.face_index
            moved_bary[on_scan] = closest.barycentric
        for _ in range(3):   # undo moves around triangles that flipped
            after = geometry.face_normals_unnormalized(moved, faces)
            flipped = np.einsum("ij,ij->i", before, after) <= 0
            if not flipped.any():
                break
            undo = np.zeros(n, dtype=bool)
            undo[faces[flipped].ravel()] = True
            moved[undo], moved_face[undo], moved_bary[undo] = vertices[undo], face[undo], bary[undo]
        vertices, face, bary = moved, moved_face, moved_bary
    return vertices, face, bary
