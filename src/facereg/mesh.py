"""FaceMesh: the one mesh type of the pipeline.

Coordinates are millimetres. Source arrays are read-only from construction on, so every derived
quantity (normals, edge table, adjacency, kd-tree, AABB tree, ray scene) is computed once per mesh
and shared by every step that uses the mesh; it can never go stale: edits make a new mesh with
:func:`dataclasses.replace` or :meth:`FaceMesh.with_vertices`. scipy, libigl and embree are
imported when a derived quantity first needs them, not with this module.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import cached_property
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg import geometry
from facereg._validate import frozen_copy


class ClosestPoints(NamedTuple):
    points: NDArray[np.float64]       # (k, 3) closest surface points, mm
    distance_mm: NDArray[np.float64]  # (k,)
    face_index: NDArray[np.int64]     # (k,) triangle containing each point
    barycentric: NDArray[np.float64]  # (k, 3) coordinates of the point in that triangle


class RayHits(NamedTuple):
    hit: NDArray[np.bool_]            # (k,) whether ray k hit the surface
    points: NDArray[np.float64]       # (k, 3) first hit (NaN where no hit)
    distance_mm: NDArray[np.float64]  # (k,) distance along the ray (inf where no hit)
    face_index: NDArray[np.int64]     # (k,) -1 where no hit


@dataclass(frozen=True, eq=False)   # eq=False: == on arrays is ambiguous
class FaceMesh:
    """Triangulated face scan in millimetres.

    Attributes
    ----------
    vertices : (n, 3) float64
        Positions in mm.
    faces : (m, 3) int64
        Triangles indexing `vertices` (quads are split on reading).
    uv : (k, 2) float64 or None
        Texture coordinates in [0, 1], v up (OBJ convention). Stored per corner through
        `face_uv`, so a vertex on a UV seam can have several.
    face_uv : (m, 3) int64 or None
        Row j gives the `uv` index of each corner of face j.
    texture : (h, w, 3) uint8 or None
        The colour image the UVs map into (RGB, row 0 at the top).
    vertex_colors : (n, 3) uint8 or None
        Per-vertex RGB.
    colors_are_false : bool
        True when the colours are a false-colour map (not skin): appearance steps ignore them.
    source_unit : str
        Unit of the file the mesh came from ('m', 'cm', 'mm', 'um'); vertices are already mm.
    name : str
        Where the mesh came from, for messages.
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int64]
    uv: NDArray[np.float64] | None = None
    face_uv: NDArray[np.int64] | None = None
    texture: NDArray[np.uint8] | None = None
    vertex_colors: NDArray[np.uint8] | None = None
    colors_are_false: bool = False
    source_unit: str = "mm"
    name: str = ""
    texture_name: str | None = field(default=None, repr=False)

    def __post_init__(self):
        vertices = frozen_copy(self.vertices, np.float64)
        if vertices.ndim != 2 or vertices.shape[1] != 3:
            raise ValueError(f"vertices must have shape (n, 3), got {vertices.shape}")
        faces = frozen_copy(np.asarray(self.faces).reshape(-1, 3), np.int64)
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
            raise ValueError(f"faces index out of range [0, {len(vertices)})")
        object.__setattr__(self, "vertices", vertices)
        object.__setattr__(self, "faces", faces)
        if (self.uv is None) != (self.face_uv is None):
            raise ValueError("uv and face_uv must be given together")
        if self.uv is not None:
            uv = frozen_copy(self.uv, np.float64)
            face_uv = frozen_copy(np.asarray(self.face_uv).reshape(-1, 3), np.int64)
            if face_uv.shape != faces.shape:
                raise ValueError(f"face_uv must have shape {faces.shape}, got {face_uv.shape}")
            if face_uv.size and (face_uv.min() < 0 or face_uv.max() >= len(uv)):
                raise ValueError(f"face_uv index out of range [0, {len(uv)})")
            object.__setattr__(self, "uv", uv)
            object.__setattr__(self, "face_uv", face_uv)
        if self.texture is not None:
            texture = frozen_copy(self.texture, np.uint8)
            if texture.ndim == 2:
                texture = frozen_copy(np.repeat(texture[:, :, None], 3, axis=2), np.uint8)
            object.__setattr__(self, "texture", texture[:, :, :3] if texture.shape[2] > 3 else texture)
        if self.vertex_colors is not None:
            colors = frozen_copy(np.asarray(self.vertex_colors)[:, :3], np.uint8)
            if len(colors) != len(vertices):
                raise ValueError(f"vertex_colors must have {len(vertices)} rows, got {len(colors)}")
            object.__setattr__(self, "vertex_colors", colors)

    # ----- construction helpers -------------------------------------------------------------
    def with_vertices(self, vertices: ArrayLike) -> "FaceMesh":
        """Same topology, UVs and colours with new vertex positions (n, 3) mm."""
        return dataclasses.replace(self, vertices=vertices)

    def transformed(self, matrix: ArrayLike) -> "FaceMesh":
        """The mesh moved by a (4, 4) similarity transform."""
        return self.with_vertices(geometry.transform_points(self.vertices, matrix))

    # ----- sizes and colour --------------------------------------------------------------------
    @property
    def vertex_count(self) -> int:
        return len(self.vertices)

    @property
    def face_count(self) -> int:
        return len(self.faces)

    @property
    def has_texture(self) -> bool:
        return self.texture is not None and self.uv is not None

    @property
    def color_kind(self) -> str:
        """'texture', 'vertex', 'false-colour' or 'none': where a vertex's real colour comes from."""
        if self.has_texture:
            return "texture"
        if self.vertex_colors is not None:
            return "false-colour" if self.colors_are_false else "vertex"
        return "none"

    @property
    def has_real_color(self) -> bool:
        return self.color_kind in ("texture", "vertex")

    @cached_property
    def vertex_uv(self) -> NDArray[np.float64] | None:
        """(n, 2) one UV per vertex (the last corner written for it); None without UVs."""
        if self.uv is None:
            return None
        out = np.full((self.vertex_count, 2), np.nan)
        out[self.faces.ravel()] = self.uv[self.face_uv.ravel()]
        out.flags.writeable = False
        return out

    @cached_property
    def vertex_rgb(self) -> NDArray[np.float64] | None:
        """(n, 3) real colour per vertex in [0, 1] (texture or vertex colours); None without."""
        kind = self.color_kind
        if kind == "texture":
            uv = np.nan_to_num(self.vertex_uv, nan=0.0)
            rgb = geometry.sample_texture(self.texture, uv)
        elif kind == "vertex":
            rgb = self.vertex_colors.astype(np.float64) / 255.0
        else:
            return None
        rgb.flags.writeable = False
        return rgb

    def surface_rgb(self, face_index: NDArray, barycentric: NDArray) -> NDArray[np.float64] | None:
        """(k, 3) real colour at surface points given by triangle and barycentric coordinates."""
        kind = self.color_kind
        if kind == "texture":
            uv = np.einsum("kj,kjd->kd", barycentric, self.uv[self.face_uv[face_index]])
            return geometry.sample_texture(self.texture, uv)
        if kind == "vertex":
            rgb = self.vertex_colors[self.faces[face_index]].astype(np.float64) / 255.0
            return np.einsum("kj,kjd->kd", barycentric, rgb)
        return None

    # ----- derived geometry (computed once) -----------------------------------------------------
    def _freeze(self, array):
        array.flags.writeable = False
        return array

    @cached_property
    def _face_crosses(self) -> NDArray[np.float64]:
        """(m, 3) :func:`geometry.face_normals_unnormalized`, shared by the three below (the same
        bits as each computing its own)."""
        return self._freeze(geometry.face_normals_unnormalized(self.vertices, self.faces))

    @cached_property
    def face_normals(self) -> NDArray[np.float64]:
        """(m, 3) unit face normals."""
        return self._freeze(geometry.normalize_rows(self._face_crosses))

    @cached_property
    def vertex_normals(self) -> NDArray[np.float64]:
        """(n, 3) area-weighted unit vertex normals; zero where no face."""
        return self._freeze(geometry.vertex_normals(self.vertices, self.faces, crosses=self._face_crosses))

    @cached_property
    def face_areas(self) -> NDArray[np.float64]:
        """(m,) triangle areas in mm^2."""
        return self._freeze(0.5 * np.linalg.norm(self._face_crosses, axis=1))

    @cached_property
    def edge_table(self) -> geometry.EdgeTable:
        """Unique edges, each face's edges (ab, bc, ca) as indices into them, faces per edge."""
        table = geometry.edge_table(self.faces)
        for array in table:
            array.flags.writeable = False
        return table

    @cached_property
    def edges(self) -> NDArray[np.int64]:
        """(e, 2) unique undirected edges."""
        return self.edge_table.edges

    @cached_property
    def boundary_edges(self) -> NDArray[np.int64]:
        """(b, 2) edges used by exactly one face (scan borders and holes), lexicographic order.

        From the edge table when it is built, else by one plain sort of the edges
        (:func:`geometry.edge_counts`, the same edges in the same order, ~2x faster than the
        table's argsort and inverse, which registration does not otherwise need).
        """
        if "edge_table" in self.__dict__:
            edges, counts = self.edge_table.edges, self.edge_table.face_count
        else:
            edges, counts = geometry.edge_counts(self.faces)
        return self._freeze(edges[counts == 1])

    @cached_property
    def mean_edge_length(self) -> float:
        e = self.edges
        return float(np.linalg.norm(self.vertices[e[:, 0]] - self.vertices[e[:, 1]], axis=1).mean())

    @cached_property
    def adjacency(self) -> "scipy.sparse.csr_matrix":
        """(n, n) edge-length adjacency (mm), for graph distances on the surface."""
        return geometry.edge_length_adjacency(self.vertices, self.faces, edges=self.edges)

    @cached_property
    def boundary_vertex_mask(self) -> NDArray[np.bool_]:
        """(n,) True on vertices of boundary edges (scan borders and holes)."""
        mask = np.zeros(self.vertex_count, dtype=bool)
        mask[self.boundary_edges.ravel()] = True
        return self._freeze(mask)

    @cached_property
    def kdtree(self) -> "scipy.spatial.cKDTree":
        """kd-tree over the vertices.

        Built without ``compact_nodes`` (node boxes split at the sliding midpoint, not shrunk to
        their points): the same answers, nearest-vertex queries of points off the surface (the
        landmark matching's ICP pairs, several mm off a scan) ~1.5x faster, and a slightly
        cheaper build. Only a tie (two vertices at exactly one distance: duplicated vertices) may
        be resolved to the other vertex; multi-point ball queries return sorted indices either way.
        """
        from scipy.spatial import cKDTree

        return cKDTree(self.vertices, compact_nodes=False)

    @cached_property
    def trimesh(self):
        """A trimesh.Trimesh view (no processing: vertex order kept) for callers that need trimesh."""
        import trimesh

        return trimesh.Trimesh(vertices=np.array(self.vertices), faces=np.array(self.faces),
                               process=False, validate=False)

    @cached_property
    def _ray_scene(self) -> "_RayScene":
        return _RayScene(self.vertices, self.faces)

    @cached_property
    def _aabb(self):
        from facereg._imports import import_igl

        igl = import_igl()
        tree = igl.AABB() if hasattr(igl, "AABB") else None
        if tree is not None:
            tree.init(self.vertices, self.faces)
        return tree

    def closest_points(self, points: ArrayLike) -> ClosestPoints:
        """Closest points on the surface to `points` (k, 3) mm (libigl AABB tree, built once)."""
        query = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        if self._aabb is not None:
            sq, face_index, closest = self._aabb.squared_distance(self.vertices, self.faces, query)
        else:
            from facereg._imports import import_igl

            sq, face_index, closest = import_igl().point_mesh_squared_distance(query, self.vertices, self.faces)
        face_index = np.asarray(face_index, dtype=np.int64).ravel()
        closest = np.asarray(closest).reshape(-1, 3)
        bary = geometry.barycentric_coordinates(closest, self.vertices[self.faces[face_index]])
        bary = np.clip(bary, 0.0, 1.0)
        bary /= bary.sum(axis=1, keepdims=True)
        return ClosestPoints(closest, np.sqrt(np.asarray(sq).ravel()), face_index, bary)

    def cast_rays(self, origins: ArrayLike, directions: ArrayLike) -> RayHits:
        """First hit of each ray (embree, scene built once). origins, directions : (k, 3)."""
        origins = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 3)
        directions = geometry.normalize_rows(np.asarray(directions, dtype=np.float64).reshape(-1, 3))
        k = len(origins)
        points = np.full((k, 3), np.nan)
        distance = np.full(k, np.inf)
        face_index = np.full(k, -1, dtype=np.int64)
        if k:
            locations, ray_index, tri_index = self._ray_scene.first_hits(origins, directions)
            if len(ray_index):
                points[ray_index] = locations
                distance[ray_index] = np.einsum("ij,ij->i", locations - origins[ray_index],
                                                directions[ray_index])
                face_index[ray_index] = tri_index
        return RayHits(face_index >= 0, points, distance, face_index)

    def barycentric_to_points(self, face_index: NDArray, barycentric: NDArray) -> NDArray[np.float64]:
        """(k, 3) surface points from triangle indices (k,) and barycentric coordinates (k, 3)."""
        return np.einsum("kj,kjd->kd", barycentric, self.vertices[self.faces[face_index]])


_TOL_ZERO = float(np.finfo(np.float64).resolution * 100)   # trimesh's tol.zero


def _unitize(vectors: NDArray) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """trimesh.util.unitize, operation for operation (same bits): rows below tol.zero -> 0."""
    norm = np.sqrt(np.dot(vectors * vectors, [1.0] * vectors.shape[1]))
    valid = norm > _TOL_ZERO
    norm[valid] **= -1
    return vectors * norm.reshape((-1, 1)), valid


class _RayScene:
    """First-hit ray casting on embree, built once per mesh.

    This is trimesh's ``RayMeshIntersector.intersects_location(..., multiple_hits=False)``
    (trimesh 4.x-5.x, embreex backend) written out operation for operation, so hits, triangles and
    locations are bit-identical to it, without importing trimesh (0.5 s at start-up): the scene
    is built on vertices shifted to their minimum and scaled to a ~100-unit box in float32, embree
    reports the triangle, and the hit point is the exact float64 intersection of the ray with
    that triangle's plane.
    """

    def __init__(self, vertices: NDArray, faces: NDArray):
        from embreex import rtcore_scene
        from embreex.mesh_construction import TriangleMesh

        vertices = np.array(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        referenced = np.zeros(len(vertices), dtype=bool)
        referenced[faces] = True
        # Minima and maxima (exact) along contiguous coordinate rows: the same values as along
        # axis 0 of the (n, 3) arrays, ~50x faster.
        used = vertices[referenced].T.copy()
        diagonal = float((np.ptp(np.array([used.min(axis=1), used.max(axis=1)]), axis=0) ** 2).sum() ** 0.5) \
            if used.shape[1] else 1.0
        diagonal = diagonal if diagonal >= _TOL_ZERO else 1.0
        self.scale = float(100.0 / diagonal)
        self.origin = np.ascontiguousarray(vertices.T).min(axis=1) if len(vertices) else vertices.min(axis=0)
        self.scene = rtcore_scene.EmbreeScene()
        TriangleMesh(scene=self.scene, vertices=((vertices - self.origin) * self.scale).astype(np.float32),
                     indices=faces.astype(np.int32))
        self.vertices, self.faces = vertices, faces

    def _planes(self, tris: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(origin (h, 3), unit normal (h, 3)) of the planes of triangles `tris`, made only for the
        triangles hit (row by row the same bits as for all faces at once, in a fraction of the time)."""
        triangles = self.vertices[self.faces[tris]]
        edges = triangles[:, 1:, :] - triangles[:, :2, :]
        unit, valid = _unitize(np.cross(edges[:, 0], edges[:, 1]))
        return triangles[:, 0, :], np.where(valid[:, None], unit, 0.0)

    def first_hits(self, origins: NDArray, directions: NDArray):
        """(locations (h, 3), ray index (h,), triangle index (h,)) of the rays that hit."""
        origins = np.array(origins, dtype=np.float64)
        directions, _ = _unitize(np.array(directions, dtype=np.float64))
        query = self.scene.run(((origins - self.origin) * self.scale).astype(np.float32),
                               directions.astype(np.float32))
        hit = query != -1
        rays = np.flatnonzero(hit)
        tris = np.asarray(query[hit], dtype=np.int64)
        plane_origins, normals = self._planes(tris)
        towards = np.dot((plane_origins - origins[rays]) * normals, [1.0] * 3)
        along = np.dot(directions[rays] * normals, [1.0] * 3)
        valid = np.abs(along) > 1e-5   # rays (nearly) parallel to the triangle's plane are dropped
        distance = np.divide(towards[valid], along[valid])
        locations = directions[rays][valid] * distance.reshape((-1, 1))
        locations += origins[rays][valid]
        return locations, rays[valid], tris[valid]


class MeshReport(NamedTuple):
    """What `facereg info` prints about a mesh."""

    vertex_count: int
    face_count: int
    bbox_min_mm: NDArray[np.float64]
    bbox_max_mm: NDArray[np.float64]
    source_unit: str
    color_kind: str              # 'texture', 'vertex', 'false-colour' or 'none'
    texture_size: tuple[int, int] | None   # (width, height) px
    uv_count: int
    boundary_loops: int
    components: int
    degenerate_faces: int
    unused_vertices: int


def mesh_report(mesh: FaceMesh, *, texture_size: tuple[int, int] | None = None) -> MeshReport:
    """Counts, bounding box, colour source and topology checks of `mesh`.

    Only what :class:`MeshReport` holds is computed: one sort of the edges serves the boundary
    loops and the components (no normals, trees or adjacency caches are built).

    `texture_size` : (width, height) px of the texture image of a mesh read without it (`facereg
    info` reads only the image's header); the report is then the one of the mesh with its texture.
    """
    n = mesh.vertex_count
    used = np.zeros(n, dtype=bool)
    used[mesh.faces.ravel()] = True
    if "edge_table" in mesh.__dict__:      # already built for other uses
        edges, counts = mesh.edge_table.edges, mesh.edge_table.face_count
    else:
        edges, counts = geometry.edge_counts(mesh.faces)
    # Components (of the mesh, of its boundary edges) counted as the vertices that are their own root.
    own_root = geometry.graph_component_roots(edges, n) == np.arange(n)
    boundary = edges[counts == 1]
    on_boundary = np.zeros(n, dtype=bool)
    on_boundary[boundary.ravel()] = True
    boundary_loops = int(np.count_nonzero(on_boundary & (geometry.graph_component_roots(boundary, n)
                                                         == np.arange(n))))
    color_kind = mesh.color_kind
    if mesh.texture is not None:
        texture_size = (mesh.texture.shape[1], mesh.texture.shape[0])
    elif texture_size is not None and mesh.uv is not None:
        texture_size, color_kind = (int(texture_size[0]), int(texture_size[1])), "texture"
    else:
        texture_size = None
    return MeshReport(
        vertex_count=mesh.vertex_count, face_count=mesh.face_count,
        bbox_min_mm=mesh.vertices[used].min(axis=0), bbox_max_mm=mesh.vertices[used].max(axis=0),
        source_unit=mesh.source_unit, color_kind=color_kind, texture_size=texture_size,
        uv_count=0 if mesh.uv is None else len(mesh.uv),
        boundary_loops=boundary_loops, components=int(np.count_nonzero(own_root & used)),
        degenerate_faces=int(geometry.degenerate_face_mask(mesh.vertices, mesh.faces).sum()),
        unused_vertices=int((~used).sum()))


def format_mesh_report(report: MeshReport, *, path, unit_given: bool) -> str:
    """The text `facereg info` prints for `report` of the mesh file `path` (lines joined by newlines).

    `unit_given` : whether the unit came from the user (else it was guessed from the face's size).
    """
    from facereg.units import MM_PER_UNIT

    factor = MM_PER_UNIT[report.source_unit]
    size = report.bbox_max_mm - report.bbox_min_mm
    guessed = "given" if unit_given else "guessed"
    color = {"texture": f"UVs + texture ({report.texture_size[0]}x{report.texture_size[1]} px, "
                        f"{report.uv_count} UVs)" if report.texture_size else "UVs, no texture",
             "vertex": "per-vertex RGB colours",
             "false-colour": "per-vertex false colours (not skin; ignored for appearance)",
             "none": "none"}[report.color_kind]
    if report.color_kind == "none" and report.uv_count:
        color = f"UVs ({report.uv_count}) but no texture image"
    lines = [
        f"file:            {path}",
        f"vertices:        {report.vertex_count}",
        f"faces:           {report.face_count} triangles",
        f"unit:            {report.source_unit} ({guessed}); shown below in mm",
        "bounding box:    min ({:.2f}, {:.2f}, {:.2f})  max ({:.2f}, {:.2f}, {:.2f})".format(
            *report.bbox_min_mm, *report.bbox_max_mm),
        "size:            {:.1f} x {:.1f} x {:.1f} mm ({:g} x {:g} x {:g} {})".format(
            *size, *(round(float(s) / factor, 3) for s in size), report.source_unit),
        f"colour:          {color}",
        f"boundary loops:  {report.boundary_loops}",
        f"components:      {report.components}",
        f"degenerate faces: {report.degenerate_faces}",
    ]
    if report.unused_vertices:
        lines.append(f"unused vertices: {report.unused_vertices}")
    return "\n".join(lines)
