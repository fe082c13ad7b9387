"""A virtual range scanner: one ray per pixel against an ICT-FaceKit instance.

Camera frame (the scan's frame): the camera sits at the origin looking down **-z**, +y up, +x to the
image's right, millimetres. A pinhole with square pixels and the principal point at the image
centre; pixel (row r, column c) looks through ((c + 0.5 - w/2) / f, -(r + 0.5 - h/2) / f, -1).

What the scanner does (:func:`scan_instance`):

* **Range image.** One ray per pixel (embree, :meth:`facereg.mesh.FaceMesh.cast_rays`) against the
  instance without its see-through parts (lacrimal fluid, eye blend, eye occlusion, eyelashes).
  A ray returns a point when its first hit is on the face skin, an eyeball (sclera, iris) or the
  mouth interior (socket, gums, tongue, teeth, visible when the jaw opens); hits on the back of the
  head/neck or the eye sockets return nothing, so the scan has the face's border.
* **Mesh.** Two triangles per 2x2 block of returning pixels; a triangle is dropped when an edge is
  longer than `max_edge_factor` pixel footprints (depth discontinuities and grazing surfaces:
  self-occlusion gaps beside the nose, at the nostrils, under the chin, between lips and teeth).
  Small islands are dropped, then unused vertices. Optional random elliptic holes and Gaussian
  depth noise along each ray.
* **Texture.** The photo from the same camera (optionally at `texture_scale` times the range
  resolution): albedo (:mod:`facereg.datasets.albedo`) times Lambert shading from a key and a fill
  light plus ambient, a small specular term (catch-lights in the eyes), sensor noise. Each vertex's
  UV is its pixel centre in that photo.
* **Ground truth.** Per vertex the model triangle the ray hit and the barycentric coordinates of
  the hit (the noise-free point); the landmarks with a line-of-sight flag and an on-scan flag.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np
from numpy.typing import NDArray

from facereg import geometry
from facereg.mesh import FaceMesh

#: Part codes stored per scan vertex (``vertex_part`` in the ground truth).
PART_CODES = {"face": 1, "head_neck": 2, "mouth_socket": 3, "gums_tongue": 4, "teeth": 5,
              "sclera": 6, "iris": 7, "eye_socket": 8}
_SCANNED = (1, 3, 4, 5, 6, 7)                      # parts that return a point
_MODEL_PARTS = {1: ("face",), 2: ("head_neck",), 3: ("mouth_socket",), 4: ("gums_tongue",),
                5: ("teeth",), 6: ("sclera_left", "sclera_right"), 7: ("iris_left", "iris_right"),
                8: ("eye_sockets",)}


class Camera(NamedTuple):
    """Pinhole camera at the origin looking down -z (+y up); focal length in pixels."""
    width: int
    height: int
    focal_px: float

    def scaled(self, scale: int) -> "Camera":
        return Camera(self.width * scale, self.height * scale, self.focal_px * scale)

    def directions(self) -> NDArray[np.float64]:
        """(h*w, 3) unit ray directions, row-major over the pixels."""
        cols, rows = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        d = np.stack([(cols - self.width / 2) / self.focal_px, -(rows - self.height / 2) / self.focal_px,
                      -np.ones_like(cols)], axis=-1).reshape(-1, 3)
        return geometry.normalize_rows(d)

    def project(self, points: NDArray) -> NDArray[np.float64]:
        """(k, 2) continuous pixel coordinates (x = column, y = row; pixel centres at +0.5)."""
        depth = -points[:, 2]
        return np.stack([points[:, 0] / depth * self.focal_px + self.width / 2,
                         -points[:, 1] / depth * self.focal_px + self.height / 2], axis=1)

    def matrix(self) -> NDArray[np.float64]:
        """(3, 3) intrinsics K mapping (x, -y, -z) camera coordinates to pixels (OpenCV style)."""
        return np.array([[self.focal_px, 0, self.width / 2], [0, self.focal_px, self.height / 2], [0, 0, 1]])


class ScanTarget(NamedTuple):
    """What the rays see: a model instance restricted to opaque parts, with part codes."""
    mesh: FaceMesh                      # triangles = model.faces[face_index]
    face_index: NDArray[np.int64]       # (t,) model triangle of each target triangle
    face_part: NDArray[np.uint8]        # (t,) part code (PART_CODES)
    face_uv: NDArray[np.float64]        # (t, 3, 2) model UVs of the corners
    normals: NDArray[np.float64]        # (26719, 3) vertex normals of the instance


class Scan(NamedTuple):
    mesh: FaceMesh                          # the raw scan (camera frame, mm), texture = photo
    vertex_face: NDArray[np.int64]          # (n,) model triangle per vertex
    vertex_barycentric: NDArray[np.float64]  # (n, 3)
    vertex_part: NDArray[np.uint8]          # (n,) PART_CODES
    vertex_noise_mm: NDArray[np.float64]    # (n,) depth noise added along the ray
    landmark_positions: NDArray[np.float64]  # (68, 3) exact, scan frame
    landmark_line_of_sight: NDArray[np.bool_]  # (68,) a camera ray reaches the landmark
    landmark_visible: NDArray[np.bool_]     # (68,) line of sight, on a scan triangle, within the gap
    landmark_gap_mm: NDArray[np.float64]    # (68,) distance to the noise-free scan triangle's plane
    landmark_vertex: NDArray[np.int64]      # (68,) nearest scan vertex, -1 if not visible


def part_codes(model) -> NDArray[np.uint8]:
    """(52220,) part code per model triangle; 0 for see-through parts (never hit)."""
    codes = np.zeros(len(model.faces), np.uint8)
    for code, parts in _MODEL_PARTS.items():
        codes[model.part_face_mask(parts)] = code
    return codes


def make_target(model, vertices: NDArray, codes: NDArray[np.uint8]) -> ScanTarget:
    """The ray target for instance `vertices` (26719, 3) already in the camera frame."""
    face_index = np.flatnonzero(codes > 0)
    faces = model.faces[face_index]
    mesh = FaceMesh(vertices=vertices, faces=faces)
    normals = geometry.vertex_normals(vertices, model.faces[codes > 0])
    return ScanTarget(mesh, face_index, codes[face_index], model.uv[model.face_uv[face_index]], normals)


def _iris_frames(model, vertices, *, iris_radius_mm: float = 6.0):
    """Per eye (eyeball centre, gaze axis, iris radius, basis u, basis v), from the instance."""
    out = []
    for side in ("left", "right"):
        iris = vertices[model.part_vertex_mask(f"iris_{side}")]
        centre = vertices[model.part_vertex_mask(f"sclera_{side}")].mean(axis=0)
        axis = geometry.normalize_rows((iris.mean(axis=0) - centre)[None])[0]
        u = geometry.normalize_rows(np.cross(axis, [0.0, 1.0, 0.0])[None])[0]
        out.append((centre, axis, iris_radius_mm, u, np.cross(axis, u)))
    return out


def shade_hits(target: ScanTarget, albedo, hits, directions: NDArray, *, model, vertices,
               lights: NDArray) -> NDArray[np.float64]:
    """(k, 3) linear RGB of the hit points (0 where no hit)."""
    rgb = np.zeros((len(directions), 3))
    ok = np.flatnonzero(hits.hit)
    if not len(ok):
        return rgb
    tri = hits.face_index[ok]
    corners = target.mesh.vertices[target.mesh.faces[tri]]
    bary = geometry.barycentric_coordinates(hits.points[ok], corners)
    part = target.face_part[tri]
    colour = np.zeros((len(ok), 3))
    face = part == PART_CODES["face"]
    uv = np.einsum("kj,kjd->kd", bary[face], target.face_uv[tri[face]])
    colour[face] = geometry.sample_texture(albedo.face, uv)
    for code, value in ((2, albedo.skin), (3, albedo.mouth), (4, albedo.gums), (5, albedo.teeth),
                        (6, albedo.sclera), (8, albedo.mouth * 0.5)):
        colour[part == code] = value
    eye = np.flatnonzero((part == PART_CODES["iris"]) | (part == PART_CODES["sclera"]))
    if len(eye):
        # the sclera is a closed ball over the iris: paint the iris disc by position on the ball
        frames = _iris_frames(model, vertices)
        p = hits.points[ok][eye]
        which = np.argmin([np.linalg.norm(p - f[0], axis=1) for f in frames], axis=0)
        r = np.full(len(eye), np.inf)
        angle = np.zeros(len(eye))
        for e, (centre, axis, radius, u, v) in enumerate(frames):
            sel = which == e
            rel = p[sel] - centre
            front = rel @ axis > 0.0
            r[sel] = np.where(front, np.hypot(rel @ u, rel @ v) / radius, np.inf)
            angle[sel] = np.arctan2(rel @ v, rel @ u)
        disc = r < 1.0
        streak = 0.8 + 0.2 * np.sin(23 * angle) * np.sin(7 * angle + 1.3)
        iris_rgb = albedo.iris[None] * streak[:, None] * np.where(r > 0.85, 0.45, 1.0)[:, None]
        iris_rgb[r < 0.4] = 0.02
        colour[eye[disc]] = iris_rgb[disc]
    normals = np.einsum("kj,kjd->kd", bary, target.normals[target.mesh.faces[tri]])
    normals = geometry.normalize_rows(normals)
    view = -directions[ok]
    flip = np.einsum("ij,ij->i", normals, view) < 0
    normals[flip] *= -1
    light = np.full(len(ok), lights[0, 3])                       # ambient in row 0
    specular = np.zeros(len(ok))
    shiny = np.where((part == 6) | (part == 7), 0.9, 0.06)
    power = np.where((part == 6) | (part == 7), 150.0, 18.0)
    for direction, intensity in zip(lights[1:, :3], lights[1:, 3]):
        lambert = np.clip(normals @ direction, 0.0, None)
        light += intensity * lambert
        half = geometry.normalize_rows(view + direction[None])
        specular += intensity * shiny * np.clip(np.einsum("ij,ij->i", normals, half), 0, None) ** power
    rgb[ok] = colour * light[:, None] + specular[:, None]
    return rgb


def random_lights(rng: np.random.Generator) -> NDArray[np.float64]:
    """(3, 4) rows: [0, 0, 0, ambient], [key direction, intensity], [fill direction, intensity]."""
    key = geometry.normalize_rows(np.array([[rng.uniform(-0.6, -0.2), rng.uniform(0.3, 0.7), 1.0]]))[0]
    fill = geometry.normalize_rows(np.array([[rng.uniform(0.3, 0.7), rng.uniform(-0.1, 0.3), 1.0]]))[0]
    return np.array([[0, 0, 0, rng.uniform(0.12, 0.2)], [*key, rng.uniform(0.7, 0.85)],
                     [*fill, rng.uniform(0.2, 0.35)]])


def _grid_triangles(index: NDArray[np.int64]):
    """Two triangles per 2x2 block of valid pixels: (faces (m, 3), cell row, cell col, kind 0/1)."""
    a, b = index[:-1, :-1], index[:-1, 1:]       # (r, c), (r, c+1)
    c, d = index[1:, :-1], index[1:, 1:]         # (r+1, c), (r+1, c+1)
    rows, cols = np.meshgrid(np.arange(index.shape[0] - 1), np.arange(index.shape[1] - 1), indexing="ij")
    faces, cell_r, cell_c, kind = [], [], [], []
    for k, tri in enumerate(((a, c, b), (b, c, d))):   # counter-clockwise seen from the camera
        ok = (tri[0] >= 0) & (tri[1] >= 0) & (tri[2] >= 0)
        faces.append(np.stack([t[ok] for t in tri], axis=1))
        cell_r.append(rows[ok])
        cell_c.append(cols[ok])
        kind.append(np.full(ok.sum(), k, np.int8))
    return (np.concatenate(faces), np.concatenate(cell_r), np.concatenate(cell_c), np.concatenate(kind))


def scan_instance(model, vertices: NDArray, albedo, camera: Camera, *,
                  rng: np.random.Generator | int | None = None, noise_mm: float = 0.1,
                  holes: float = 2.0, hole_radius_mm: tuple[float, float] = (2.0, 6.0),
                  texture_scale: int = 2, max_edge_factor: float = 5.0,
                  min_island_fraction: float = 0.003, max_landmark_gap_mm: float = 0.5,
                  codes: NDArray | None = None) -> Scan:
    """Scan an ICT instance whose `vertices` (26719, 3) are already in the camera frame (mm).

    Parameters
    ----------
    model : IctModel
    vertices : (26719, 3) float
        The instance, posed in the camera frame (the camera looks down -z).
    albedo : Albedo
        The person's colours (:func:`facereg.datasets.albedo.paint_albedo`).
    camera : Camera
        Range-image resolution and focal length; the photo is `texture_scale` times larger.
    rng : Generator, int or None
        Draws holes, depth noise, lights and sensor noise.
    noise_mm : float
        Standard deviation of the depth noise along each ray, mm.
    holes : float
        Mean number of random elliptic holes (Poisson), radii in `hole_radius_mm`.
    max_edge_factor : float
        Triangles with an edge longer than this many pixel footprints are dropped.
    min_island_fraction : float
        Connected pieces with fewer than this fraction of the vertices are dropped.
    max_landmark_gap_mm : float
        A landmark counts as visible when a camera ray reaches it, it projects into a scan
        triangle, and that (noise-free) triangle's plane passes within this distance of it;
        creases the range grid bridges (closed lips at low resolution) fail the last test.
    codes : (52220,) uint8, optional
        :func:`part_codes` of the model, if already computed.
    """
    rng = np.random.default_rng(rng)
    codes = part_codes(model) if codes is None else codes
    target = make_target(model, vertices, codes)
    lights = random_lights(rng)

    # --- range image
    directions = camera.directions()
    hits = target.mesh.cast_rays(np.zeros_like(directions), directions)
    part = np.zeros(len(directions), np.uint8)
    part[hits.hit] = target.face_part[hits.face_index[hits.hit]]
    valid = np.isin(part, _SCANNED)
    h, w = camera.height, camera.width
    valid = valid.reshape(h, w)
    footprint = 1.0 / camera.focal_px                   # mm per pixel per mm of depth
    hole_count = int(rng.poisson(holes)) if holes > 0 else 0
    if hole_count and valid.any():
        rows, cols = np.nonzero(valid)
        pick = rng.integers(len(rows), size=hole_count)
        mask = np.zeros((h, w), np.uint8)
        for r, c in zip(rows[pick], cols[pick]):
            depth = hits.distance_mm[r * w + c]
            axes = rng.uniform(*hole_radius_mm, size=2) / (depth * footprint)
            cv2.ellipse(mask, (int(c), int(r)), (max(1, int(round(axes[0]))), max(1, int(round(axes[1])))),
                        float(rng.uniform(0, 180)), 0, 360, 1, -1)
        valid &= mask == 0
    noise = rng.normal(0.0, noise_mm, size=len(directions)) if noise_mm > 0 else np.zeros(len(directions))

    index = np.full(h * w, -1, np.int64)
    flat = np.flatnonzero(valid.ravel())
    index[flat] = np.arange(len(flat))
    faces, cell_r, cell_c, kind = _grid_triangles(index.reshape(h, w))
    clean = hits.points[flat]
    depth = hits.distance_mm[flat]
    edge = np.max([np.linalg.norm(clean[faces[:, i]] - clean[faces[:, (i + 1) % 3]], axis=1)
                   for i in range(3)], axis=0)
    limit = max_edge_factor * footprint * depth[faces].mean(axis=1)
    keep = edge <= limit
    faces, cell_r, cell_c, kind = faces[keep], cell_r[keep], cell_c[keep], kind[keep]
    if len(faces):
        labels = geometry.connected_component_labels(faces, len(flat))
        used = np.zeros(len(flat), bool)
        used[faces.ravel()] = True
        sizes = np.bincount(labels[used], minlength=labels.max() + 1)
        big = sizes >= max(10, min_island_fraction * used.sum())
        keep = big[labels[faces[:, 0]]]
        faces, cell_r, cell_c, kind = faces[keep], cell_r[keep], cell_c[keep], kind[keep]
    used = np.zeros(len(flat), bool)
    used[faces.ravel()] = True
    renumber = np.cumsum(used) - 1
    faces = renumber[faces]
    pixels = flat[used]
    vertices_out = (directions[pixels] * (hits.distance_mm[pixels] + noise[pixels])[:, None])

    # --- photo (texture) from the same camera
    photo_camera = camera.scaled(texture_scale)
    photo_dirs = photo_camera.directions()
    photo_hits = target.mesh.cast_rays(np.zeros_like(photo_dirs), photo_dirs)
    rgb = shade_hits(target, albedo, photo_hits, photo_dirs, model=model, vertices=vertices,
                     lights=lights)
    photo = rgb.reshape(photo_camera.height, photo_camera.width, 3).astype(np.float32)
    photo = cv2.GaussianBlur(photo, (0, 0), 0.5 * texture_scale)
    photo += rng.normal(0.0, 0.006, size=photo.shape).astype(np.float32)
    photo = np.clip(np.round(photo * 255.0), 0, 255).astype(np.uint8)
    rows, cols = np.divmod(pixels, w)
    uv = np.stack([(cols + 0.5) / w, 1.0 - (rows + 0.5) / h], axis=1)
    mesh = FaceMesh(vertices=vertices_out, faces=faces, uv=uv, face_uv=faces, texture=photo,
                    name="synthetic scan")

    # --- ground truth
    tri = hits.face_index[pixels]
    corners = target.mesh.vertices[target.mesh.faces[tri]]
    bary = geometry.barycentric_coordinates(hits.points[pixels], corners)
    lm_index = model.landmark_vertices()
    lm = vertices[lm_index]
    distance = np.linalg.norm(lm, axis=1)
    sight = target.mesh.cast_rays(np.zeros_like(lm), lm)
    line_of_sight = sight.hit & (sight.distance_mm >= distance - 1.0)
    kept = np.zeros((2, h - 1, w - 1), bool)
    kept[kind, cell_r, cell_c] = True
    xy = camera.project(lm) - 0.5                       # grid coordinates of pixel centres
    c0, r0 = np.floor(xy[:, 0]).astype(int), np.floor(xy[:, 1]).astype(int)
    inside = (c0 >= 0) & (r0 >= 0) & (c0 < w - 1) & (r0 < h - 1)
    second = (xy[:, 0] - c0) + (xy[:, 1] - r0) > 1.0
    on_scan = np.zeros(len(lm), bool)
    on_scan[inside] = kept[second[inside].astype(int), r0[inside], c0[inside]]
    # distance from the landmark to the plane of the noise-free scan triangle it projects into
    gap = np.full(len(lm), np.inf)
    sel = np.flatnonzero(on_scan)
    if len(sel):
        r, c, k = r0[sel], c0[sel], second[sel]
        corners_rc = np.where(k[:, None, None], np.array([[0, 1], [1, 0], [1, 1]]),
                              np.array([[0, 0], [1, 0], [0, 1]]))
        pix = (r[:, None] + corners_rc[:, :, 0]) * w + (c[:, None] + corners_rc[:, :, 1])
        tri_pts = hits.points[pix]
        normal = np.cross(tri_pts[:, 1] - tri_pts[:, 0], tri_pts[:, 2] - tri_pts[:, 0])
        normal = geometry.normalize_rows(normal)
        gap[sel] = np.abs(np.einsum("ij,ij->i", normal, lm[sel] - tri_pts[:, 0]))
    visible = line_of_sight & on_scan & (gap < max_landmark_gap_mm)
    vertex = np.full(len(lm), -1, np.int64)
    if visible.any() and len(vertices_out):
        vertex[visible] = mesh.kdtree.query(lm[visible])[1]
    return Scan(mesh, target.face_index[tri], bary, target.face_part[tri], noise[pixels], lm,
                line_of_sight, visible, gap, vertex)
