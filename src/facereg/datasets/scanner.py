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

Framings (:data:`FRAMINGS`) widen what a scan holds, as real captures do: ``face`` is the above
(face region only); ``head`` also returns the head/neck hits (scalp, ears, neck, back of the head
where visible) under a hair cap (:func:`hair_cap`: the scalp raised 4-14 mm with bumps, hair
colour); ``shoulders`` adds a clothed torso proxy under the neck (:func:`torso_proxy`: a
superellipsoid with sloping shoulders and folds) and spikes at the silhouette (boundary vertices
pushed 5-40 mm along their ray, the thin-triangle artefacts of mixed pixels); ``profile`` is the
head framing seen from 45-70 degrees yaw (the pose is drawn by :mod:`facereg.datasets.synth`).
Hits on a proxy (hair, torso) have no ICT triangle: ``vertex_face`` is -1 there.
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
              "sclera": 6, "iris": 7, "eye_socket": 8, "hair": 9, "torso": 10}
_SCANNED = (1, 3, 4, 5, 6, 7)                      # parts that return a point (face framing)
_SCANNED_HEAD = _SCANNED + (2, 9, 10)              # ... with the head, neck and proxies


class Framing(NamedTuple):
    """What one framing scans: the head/neck, a hair cap, a torso; field of view and spikes."""
    head: bool               # head/neck hits return points
    hair: bool               # a hair cap over the scalp
    torso: bool              # a clothed torso proxy under the neck
    field_scale: float       # image height covers field_mm x this at the nominal distance
    centre_mm: float         # the head pivot sits this far above the image centre (camera y)
    spikes: float            # share of silhouette vertices pushed along their ray
    profile: bool            # yaw drawn from the profile range


#: The framings of :func:`scan_instance` / :func:`facereg.datasets.synth.synthesize_dataset`.
FRAMINGS = {"face": Framing(False, False, False, 1.0, 0.0, 0.0, False),
            "head": Framing(True, True, False, 1.4, 0.0, 0.04, False),
            "shoulders": Framing(True, True, True, 2.1, 70.0, 0.12, False),
            "profile": Framing(True, True, False, 1.4, 0.0, 0.04, True)}


class Proxy(NamedTuple):
    """A surface the ICT model lacks (hair cap, torso), in the same frame as the instance."""
    vertices: NDArray[np.float64]   # (m, 3) mm
    faces: NDArray[np.int64]        # (f, 3)
    part: int                       # PART_CODES value
    colour: NDArray[np.float64]     # (m, 3) linear RGB albedo


def _fourier_noise(points: NDArray, rng: np.random.Generator, wavelength_mm: float, *,
                   terms: int = 16) -> NDArray[np.float64]:
    """(k,) smooth random field of about unit standard deviation, features ~`wavelength_mm`."""
    directions = geometry.normalize_rows(rng.normal(size=(terms, 3)))
    frequency = 2 * np.pi / (wavelength_mm * rng.uniform(0.7, 1.4, size=terms))
    phase = rng.uniform(0, 2 * np.pi, size=terms)
    return np.sqrt(2.0 / terms) * np.sin(points @ (directions * frequency[:, None]).T + phase).sum(axis=1)


def hair_cap(model, vertices: NDArray, codes: NDArray[np.uint8], rng: np.random.Generator, *,
             colour: NDArray) -> Proxy:
    """A bumpy hair cap over the scalp of instance `vertices` (26719, 3), **model frame** (y up,
    z forward, mm).

    The hairline is a tilted plane through the front hairline (40-65 mm above the brows) and the
    nape (slope 0.8-1.0 in y per z); above it the skin (face and head/neck parts, subdivided
    twice) is raised along its normal by 4-14 mm (per person) with 1-3 mm bumps of ~12 mm and
    fine 0.5 mm grain, tapering to 0 over 20 mm at the hairline. Colour: `colour` with strand
    streaks.
    """
    import trimesh

    landmarks = vertices[model.landmark_vertices()]
    brow = landmarks[[19, 24]].mean(axis=0)
    slope = rng.uniform(0.8, 1.0)
    offset = brow[1] + rng.uniform(40.0, 65.0) - slope * brow[2]
    skin = model.faces[(codes == PART_CODES["face"]) | (codes == PART_CODES["head_neck"])]
    normals = geometry.vertex_normals(vertices, skin)
    height = vertices[:, 1] - (slope * vertices[:, 2] + offset)
    keep = np.all(height[skin] > -2.0, axis=1)
    faces = skin[keep]
    used = np.unique(faces)
    renumber = np.full(len(vertices), -1, np.int64)
    renumber[used] = np.arange(len(used))
    points, faces = vertices[used], renumber[faces]
    attributes = {"normal": normals[used], "height": height[used]}
    for _ in range(2):
        points, faces, attributes = trimesh.remesh.subdivide(points, faces, vertex_attributes=attributes)
    taper = np.clip(attributes["height"] / 20.0, 0.0, 1.0)
    taper = taper * taper * (3 - 2 * taper)
    thickness = rng.uniform(4.0, 14.0)
    lift = taper * np.clip(thickness * (1 + 0.25 * _fourier_noise(points, rng, 60.0))
                           + rng.uniform(1.0, 3.0) * _fourier_noise(points, rng, 12.0)
                           + 0.5 * _fourier_noise(points, rng, 3.0, terms=24), 0.0, None)
    points = points + geometry.normalize_rows(attributes["normal"]) * lift[:, None]
    streak = 0.75 + 0.25 * np.tanh(_fourier_noise(points * [3.0, 1.0, 1.0], rng, 6.0, terms=24))
    return Proxy(points, np.asarray(faces, np.int64), PART_CODES["hair"], colour[None] * streak[:, None])


def torso_proxy(model, vertices: NDArray, rng: np.random.Generator, *, colour: NDArray,
                steps: tuple[int, int] = (128, 64)) -> Proxy:
    """A clothed neck-to-chest proxy under instance `vertices` (26719, 3), **model frame**.

    A superellipsoid (half-widths 170-205 mm across, 95-120 mm deep, 150 mm tall, squarish)
    whose top sits 20-35 mm above the lower cut of the ICT neck (the neck enters it), with
    shoulders sloping 45-70 mm down to the sides and 2-4 mm folds; `colour` with a faint weave.
    """
    neck = vertices[model.part_vertex_mask("head_neck")]
    bottom = neck[neck[:, 1] < neck[:, 1].min() + 15.0]
    centre_x, centre_z = bottom[:, 0].mean(), bottom[:, 2].mean()
    ax, ay, az = rng.uniform(170.0, 205.0), 150.0, rng.uniform(95.0, 120.0)
    top = neck[:, 1].min() + rng.uniform(20.0, 35.0)
    e_vertical, e_horizontal = 0.45, 0.6
    nu, nv = steps
    u = np.linspace(0, 2 * np.pi, nu, endpoint=False)
    v = np.linspace(-np.pi / 2, np.pi / 2, nv)
    uu, vv = np.meshgrid(u, v)

    def power(x, e):
        return np.sign(x) * np.abs(x) ** e

    x = ax * power(np.cos(vv), e_vertical) * power(np.cos(uu), e_horizontal)
    z = az * power(np.cos(vv), e_vertical) * power(np.sin(uu), e_horizontal)
    y = ay * power(np.sin(vv), e_vertical)
    y = y - rng.uniform(45.0, 70.0) * (x / ax) ** 2 * np.clip(y / ay + 0.5, 0.0, 1.0)
    points = np.stack([x + centre_x, y + top - ay, z + centre_z - 10.0], axis=-1).reshape(-1, 3)
    grid = np.arange(nu * nv).reshape(nv, nu)
    a, b = grid[:-1], np.roll(grid, -1, axis=1)[:-1]
    c, d = grid[1:], np.roll(grid, -1, axis=1)[1:]
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([b, d, c], -1).reshape(-1, 3)])
    normals = geometry.vertex_normals(points, faces)
    points = points + normals * (rng.uniform(2.0, 4.0) * _fourier_noise(points, rng, 80.0))[:, None]
    weave = 1.0 + 0.08 * _fourier_noise(points, rng, 25.0)
    return Proxy(points, faces, PART_CODES["torso"], np.clip(colour[None] * weave[:, None], 0, 1))


def transform_proxy(proxy: Proxy, pose: NDArray) -> Proxy:
    """`proxy` moved by the (4, 4) rigid `pose`."""
    return proxy._replace(vertices=proxy.vertices @ pose[:3, :3].T + pose[:3, 3])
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
    normals: NDArray[np.float64]        # (26719 + proxy vertices, 3) vertex normals
    vertex_colour: NDArray[np.float64] | None = None   # (same, 3) albedo of proxy vertices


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


def make_target(model, vertices: NDArray, codes: NDArray[np.uint8], proxies: tuple[Proxy, ...] = ()
                ) -> ScanTarget:
    """The ray target for instance `vertices` (26719, 3) already in the camera frame, plus
    `proxies` (same frame; their triangles get model triangle -1)."""
    face_index = np.flatnonzero(codes > 0)
    faces = model.faces[face_index]
    normals = geometry.vertex_normals(vertices, model.faces[codes > 0])
    if not proxies:
        mesh = FaceMesh(vertices=vertices, faces=faces)
        return ScanTarget(mesh, face_index, codes[face_index], model.uv[model.face_uv[face_index]], normals)
    all_vertices, all_faces, parts, colours = [vertices], [faces], [codes[face_index]], [np.zeros_like(vertices)]
    all_normals, start = [normals], len(vertices)
    for proxy in proxies:
        all_vertices.append(proxy.vertices)
        all_faces.append(proxy.faces + start)
        parts.append(np.full(len(proxy.faces), proxy.part, np.uint8))
        colours.append(proxy.colour)
        all_normals.append(geometry.vertex_normals(proxy.vertices, proxy.faces))
        start += len(proxy.vertices)
    extra = sum(len(p.faces) for p in proxies)
    mesh = FaceMesh(vertices=np.concatenate(all_vertices), faces=np.concatenate(all_faces))
    face_uv = np.concatenate([model.uv[model.face_uv[face_index]], np.zeros((extra, 3, 2))])
    return ScanTarget(mesh, np.concatenate([face_index, np.full(extra, -1, np.int64)]), np.concatenate(parts),
                      face_uv, np.concatenate(all_normals), np.concatenate(colours))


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
    proxy = (part == PART_CODES["hair"]) | (part == PART_CODES["torso"])
    if proxy.any():
        colour[proxy] = np.einsum("kj,kjd->kd", bary[proxy],
                                  target.vertex_colour[target.mesh.faces[tri[proxy]]])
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
                  codes: NDArray | None = None, framing: str = "face", proxies: tuple[Proxy, ...] = (),
                  spike_mm: tuple[float, float] = (5.0, 40.0)) -> Scan:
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
    framing : str
        A :data:`FRAMINGS` key: which parts return points and the share of silhouette spikes
        (the field of view and the pose are the caller's: camera and `vertices`).
    proxies : tuple of Proxy
        Extra surfaces in the camera frame (:func:`hair_cap`, :func:`torso_proxy` moved by
        :func:`transform_proxy`); they occlude in every framing and return points in those
        that scan the head.
    spike_mm : (float, float)
        Range of the silhouette spikes' push along the ray, mm.
    """
    rng = np.random.default_rng(rng)
    codes = part_codes(model) if codes is None else codes
    setup = FRAMINGS[framing]
    target = make_target(model, vertices, codes, tuple(proxies))
    lights = random_lights(rng)

    # --- range image
    directions = camera.directions()
    hits = target.mesh.cast_rays(np.zeros_like(directions), directions)
    part = np.zeros(len(directions), np.uint8)
    part[hits.hit] = target.face_part[hits.face_index[hits.hit]]
    valid = np.isin(part, _SCANNED_HEAD if setup.head else _SCANNED)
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
    spiked = np.zeros(h * w, bool)
    if setup.spikes > 0 and len(faces):
        # mixed pixels at the silhouette: a share of the border vertices slides back along its ray
        border = np.unique(geometry.boundary_edges(faces))
        chosen = border[rng.random(len(border)) < setup.spikes]
        noise[pixels[chosen]] += rng.uniform(*spike_mm, size=len(chosen))
        spiked[pixels[chosen]] = True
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
        gap[sel[spiked[pix].any(axis=1)]] = np.inf      # a spike corner: the scan is not there
    visible = line_of_sight & on_scan & (gap < max_landmark_gap_mm)
    vertex = np.full(len(lm), -1, np.int64)
    if visible.any() and len(vertices_out):
        vertex[visible] = mesh.kdtree.query(lm[visible])[1]
    return Scan(mesh, target.face_index[tri], bary, target.face_part[tri], noise[pixels], lm,
                line_of_sight, visible, gap, vertex)
