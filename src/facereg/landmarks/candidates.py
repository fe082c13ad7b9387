"""Candidate points for structural landmark matching (paper Sec. III-A: the input graph G_i).

The paper takes Shi-Tomasi "good features to track" [16] on the texture image as candidates.
Here they are mapped back to the surface through the UV parametrisation (a rasterised
UV -> triangle lookup image), and completed by detectors that measurably help (see
:func:`detect_candidates`): colour corners on a frontal orthographic rendering for
vertex-coloured meshes, curvature extrema, and a dense fallback grid, so that every landmark has
a candidate near it even on a bland patch of skin. One cap and one minimum spacing in mm apply
across all detectors.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from facereg import geometry
from facereg.attributes.color import texture_mm_per_pixel
from facereg.attributes.curvature import Curvatures, principal_curvatures
from facereg.errors import MeshQualityError
from facereg.mesh import FaceMesh

class Candidates(NamedTuple):
    points: NDArray[np.float64]        # (c, 3) surface points, mm
    vertex_index: NDArray[np.int64]    # (c,) nearest vertex of each point's triangle
    face_index: NDArray[np.int64]      # (c,) triangle holding each point
    barycentric: NDArray[np.float64]   # (c, 3) coordinates of the point in that triangle
    source: NDArray[np.str_]           # (c,) detector: 'texture', 'render', 'curvature', 'grid'
    score: NDArray[np.float64]         # (c,) detector strength in [0, 1] (1 = strongest of its kind)


class SurfaceLookup(NamedTuple):
    """Which triangle covers each pixel of an image, and where in it."""

    face_index: NDArray[np.int32]      # (h, w) triangle per pixel, -1 where none
    barycentric: NDArray[np.float32]   # (h, w, 3) coordinates of the pixel centre in it


class Rendering(NamedTuple):
    image: NDArray[np.uint8]           # (h, w, 3) RGB, row 0 at the top
    lookup: SurfaceLookup
    triangles_xy: NDArray[np.float64]  # (m, 3, 2) each triangle's corners in pixel coordinates
    axes: NDArray[np.float64]          # (3, 3) rows: image x (right), image y (down), view direction
    mm_per_pixel: float


# ----- rasterisation -----------------------------------------------------------------------

def rasterize_triangles(triangles_xy: NDArray, shape: tuple[int, int], *,
                        depth: NDArray | None = None, batch_pixels: int = 4_000_000) -> SurfaceLookup:
    """Rasterise triangles given in pixel coordinates (x right, y down; pixel centres at integers).

    Parameters
    ----------
    triangles_xy : (m, 3, 2) float
        Corner positions in pixels.
    shape : (h, w)
        Image size.
    depth : (m, 3) float, optional
        Depth of each corner; where triangles overlap the smallest interpolated depth wins
        (z-buffer). Without it, a later triangle overwrites an earlier one.
    batch_pixels : int
        Bounding-box pixels tested per batch (bounds memory to ~100 bytes per pixel).

    Returns
    -------
    SurfaceLookup
        Per pixel: the covering triangle (-1 if none) and the pixel centre's barycentric coordinates.
    """
    height, width = shape
    tri = np.asarray(triangles_xy, dtype=np.float64)
    face_image = np.full(height * width, -1, dtype=np.int32)
    bary_image = np.zeros((height * width, 3), dtype=np.float32)
    depth_image = np.full(height * width, np.inf) if depth is not None else None
    x0 = np.clip(np.ceil(tri[:, :, 0].min(axis=1)), 0, width).astype(np.int64)
    x1 = np.clip(np.floor(tri[:, :, 0].max(axis=1)), -1, width - 1).astype(np.int64)
    y0 = np.clip(np.ceil(tri[:, :, 1].min(axis=1)), 0, height).astype(np.int64)
    y1 = np.clip(np.floor(tri[:, :, 1].max(axis=1)), -1, height - 1).astype(np.int64)
    box_w = np.maximum(x1 - x0 + 1, 0)
    box_h = np.maximum(y1 - y0 + 1, 0)
    counts = box_w * box_h
    # Triangles in batches whose bounding boxes hold about `batch_pixels` pixels in total.
    batch_id = (np.cumsum(counts) - 1) // batch_pixels if len(counts) else np.zeros(0, np.int64)
    for index in np.split(np.arange(len(tri)), np.flatnonzero(np.diff(batch_id)) + 1):
        cnt = counts[index]
        if cnt.sum() == 0:
            continue
        face = np.repeat(index, cnt)
        offset = np.arange(cnt.sum()) - np.repeat(np.cumsum(cnt) - cnt, cnt)
        px = x0[face] + offset % box_w[face]
        py = y0[face] + offset // box_w[face]
        a, b, c = tri[face, 0], tri[face, 1], tri[face, 2]
        e1, e2 = b - a, c - a
        det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
        safe = np.where(np.abs(det) > 1e-12, det, 1.0)
        rx, ry = px - a[:, 0], py - a[:, 1]
        beta = (rx * e2[:, 1] - ry * e2[:, 0]) / safe
        gamma = (e1[:, 0] * ry - e1[:, 1] * rx) / safe
        alpha = 1.0 - beta - gamma
        eps = 1e-7
        inside = (np.abs(det) > 1e-12) & (alpha >= -eps) & (beta >= -eps) & (gamma >= -eps)
        face, pixel = face[inside], (py * width + px)[inside]
        bary = np.stack([alpha, beta, gamma], axis=1)[inside]
        if depth_image is not None:
            z = np.einsum("kj,kj->k", bary, depth[face])
            order = np.lexsort((z, pixel))                      # by pixel, nearest first
            pixel, face, bary, z = pixel[order], face[order], bary[order], z[order]
            first = np.ones(len(pixel), dtype=bool)
            first[1:] = pixel[1:] != pixel[:-1]
            pixel, face, bary, z = pixel[first], face[first], bary[first], z[first]
            closer = z < depth_image[pixel]
            pixel, face, bary, z = pixel[closer], face[closer], bary[closer], z[closer]
            depth_image[pixel] = z
        face_image[pixel] = face
        bary_image[pixel] = bary
    return SurfaceLookup(face_image.reshape(height, width), bary_image.reshape(height, width, 3))


def uv_pixels(uv: NDArray, shape: tuple[int, int]) -> NDArray[np.float64]:
    """UVs (.., 2) in [0, 1], v up, to texture pixel coordinates (x right, y down).

    The same convention as :func:`facereg.geometry.sample_texture`: u = 0 and u = 1 are the
    centres of the first and last columns.
    """
    height, width = shape
    return np.stack([uv[..., 0] * (width - 1), (1.0 - uv[..., 1]) * (height - 1)], axis=-1)


def uv_lookup(mesh: FaceMesh, shape: tuple[int, int] | None = None) -> SurfaceLookup:
    """Triangle and barycentric coordinates behind every texture pixel (per-corner UVs, so seams
    and atlas charts are handled); pixels no triangle covers have face_index -1.

    shape : (height, width), optional
        Image size (default the texture's; another size for a resized texture).
    """
    if not mesh.has_texture:
        raise MeshQualityError("the mesh has no texture and UVs: there is no texture image to map")
    shape = mesh.texture.shape[:2] if shape is None else shape
    return rasterize_triangles(uv_pixels(mesh.uv[mesh.face_uv], shape), shape)


def frontal_direction(mesh: FaceMesh) -> NDArray[np.float64]:
    """Unit direction the scan faces: the area-weighted mean face normal (viewer side of an open
    face scan)."""
    normal = geometry.area_weighted_normal_sum(mesh.face_normals, mesh.face_areas)
    length = np.linalg.norm(normal)
    return normal / length if length > 0 else np.array([0.0, 0.0, 1.0])


def render_orthographic(mesh: FaceMesh, *, view_direction: NDArray | None = None,
                        mm_per_pixel: float = 0.5, max_pixels: int = 4_000_000) -> Rendering:
    """Orthographic colour image of the mesh seen from `view_direction` (default: frontal).

    view_direction : (3,) float, optional
        Direction from the face towards the viewer (default :func:`frontal_direction`).
    mm_per_pixel : float
        Pixel size; raised if the image would exceed `max_pixels`.
    """
    toward_viewer = geometry.normalize_rows(np.asarray(
        frontal_direction(mesh) if view_direction is None else view_direction, dtype=np.float64
    ).reshape(1, 3))[0]
    helper = np.array([0.0, 1.0, 0.0]) if abs(toward_viewer[1]) < 0.9 else np.array([0.0, 0.0, -1.0])
    right = np.cross(helper, toward_viewer)
    right /= np.linalg.norm(right)
    up = np.cross(toward_viewer, right)
    axes = np.stack([right, -up, -toward_viewer])                  # image x, image y (down), depth
    local = mesh.vertices @ axes.T
    low, high = local[:, :2].min(axis=0), local[:, :2].max(axis=0)
    extent = high - low
    mm_per_pixel = max(mm_per_pixel, float(np.sqrt(extent[0] * extent[1] / max_pixels)))
    width, height = (np.ceil(extent / mm_per_pixel).astype(int) + 1).tolist()
    pixel = (local[:, :2] - low) / mm_per_pixel
    triangles_xy = pixel[mesh.faces]
    lookup = rasterize_triangles(triangles_xy, (height, width), depth=local[mesh.faces, 2])
    covered = lookup.face_index >= 0
    image = np.zeros((height, width, 3), dtype=np.uint8)
    if mesh.has_real_color:
        rgb = mesh.surface_rgb(lookup.face_index[covered], lookup.barycentric[covered].astype(np.float64))
        image[covered] = np.clip(np.round(rgb * 255.0), 0, 255).astype(np.uint8)
    return Rendering(image, lookup, triangles_xy, axes, mm_per_pixel)


# ----- detectors ---------------------------------------------------------------------------

def _shi_tomasi(image: NDArray, lookup: SurfaceLookup, *, max_corners: int, quality_level: float,
                min_distance_px: float, block_size: int, border_px: int):
    """Shi-Tomasi corners of `image` inside the covered pixels of `lookup`, refined to subpixel.

    Returns xy (k, 2) pixel positions and score (k,) in [0, 1], strongest first.
    """
    import cv2

    covered = (lookup.face_index >= 0).astype(np.uint8)
    # Chart borders of a texture atlas (skin next to the black background) are the strongest
    # corners of the image and are no feature of the face: keep corners off them.
    kernel = np.ones((2 * border_px + 1, 2 * border_px + 1), np.uint8)
    # Outside the image counts as uncovered, so edges meeting the image border are no corners.
    mask = (cv2.erode(covered, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
            if border_px > 0 else covered)
    gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
    corners = cv2.goodFeaturesToTrack(gray, maxCorners=int(max_corners), qualityLevel=quality_level,
                                      minDistance=float(min_distance_px), mask=mask * 255,
                                      blockSize=int(block_size), useHarrisDetector=False)
    if corners is None:
        return np.zeros((0, 2)), np.zeros(0)
    corners = corners.reshape(-1, 1, 2).astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 20, 0.01)
    window = max(2, block_size // 2)
    refined = cv2.cornerSubPix(gray, corners.copy(), (window, window), (-1, -1), criteria).reshape(-1, 2)
    # Keep the refinement only where it stayed close (it may wander on weak corners).
    moved = np.linalg.norm(refined - corners.reshape(-1, 2), axis=1) > 2 * window
    xy = np.where(moved[:, None], corners.reshape(-1, 2), refined).astype(np.float64)
    eigen = cv2.cornerMinEigenVal(gray, blockSize=int(block_size))
    col = np.clip(np.round(xy[:, 0]).astype(int), 0, gray.shape[1] - 1)
    row = np.clip(np.round(xy[:, 1]).astype(int), 0, gray.shape[0] - 1)
    score = eigen[row, col].astype(np.float64)
    score = score / score.max() if score.size and score.max() > 0 else np.ones_like(score)
    return xy, score


def _locate_subpixel(lookup: SurfaceLookup, triangles_xy: NDArray, xy: NDArray
                     ) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.bool_]]:
    """Triangle and barycentric coordinates of subpixel points `xy` (k, 2).

    The lookup holds pixel centres; a subpixel point can fall in a neighbouring triangle, so the
    triangles of the four surrounding pixel centres are tried and the one containing the point
    (largest smallest coordinate) wins. Returns face (k,), barycentric (k, 3), found (k,).
    """
    height, width = lookup.face_index.shape
    x0, y0 = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
    options = []
    for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
        col, row = np.clip(x0 + dx, 0, width - 1), np.clip(y0 + dy, 0, height - 1)
        options.append(lookup.face_index[row, col].astype(np.int64))
    options = np.stack(options, axis=1) if len(xy) else np.zeros((0, 4), np.int64)   # (k, 4)
    k = len(xy)
    tri = triangles_xy[np.maximum(options, 0).ravel()]                    # (4k, 3, 2)
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    r = np.repeat(xy, 4, axis=0) - a
    det = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    det = np.where(np.abs(det) > 1e-12, det, 1e-12)
    beta = (r[:, 0] * e2[:, 1] - r[:, 1] * e2[:, 0]) / det
    gamma = (e1[:, 0] * r[:, 1] - e1[:, 1] * r[:, 0]) / det
    bary = np.stack([1.0 - beta - gamma, beta, gamma], axis=1).reshape(k, 4, 3)
    quality = np.where(options >= 0, bary.min(axis=2), -np.inf)
    best = np.argmax(quality, axis=1)
    face = options[np.arange(k), best]
    bary = np.clip(bary[np.arange(k), best], 0.0, 1.0)
    bary /= np.maximum(bary.sum(axis=1, keepdims=True), 1e-12)
    return face, bary, face >= 0


def _texture_corners(mesh: FaceMesh, *, max_corners, quality_level, min_distance_mm, image_mm_per_pixel,
                     block_size):
    import cv2

    texel = texture_mm_per_pixel(mesh)
    texture = mesh.texture
    scale = min(1.0, texel / image_mm_per_pixel) if np.isfinite(texel) else 1.0
    if scale < 1.0:      # corners at facial scale, not pores and JPEG blocks
        size = (max(1, round(texture.shape[1] * scale)), max(1, round(texture.shape[0] * scale)))
        texture = cv2.resize(texture, size, interpolation=cv2.INTER_AREA)
    shape = texture.shape[:2]
    lookup = uv_lookup(mesh, shape)
    tri_xy = uv_pixels(mesh.uv[mesh.face_uv], shape)
    pixel_mm = texel / scale if np.isfinite(texel) else 1.0
    xy, score = _shi_tomasi(texture, lookup, max_corners=max_corners, quality_level=quality_level,
                            min_distance_px=min_distance_mm / pixel_mm, block_size=block_size,
                            border_px=block_size)
    face_index, bary, found = _locate_subpixel(lookup, tri_xy, xy)
    return face_index[found], bary[found], score[found]


def _render_corners(mesh: FaceMesh, *, max_corners, quality_level, min_distance_mm, image_mm_per_pixel,
                    block_size, view_direction):
    rendering = render_orthographic(mesh, view_direction=view_direction, mm_per_pixel=image_mm_per_pixel)
    xy, score = _shi_tomasi(rendering.image, rendering.lookup, max_corners=max_corners,
                            quality_level=quality_level,
                            min_distance_px=min_distance_mm / rendering.mm_per_pixel,
                            block_size=block_size, border_px=block_size)
    # Back to the surface: the ray through the subpixel corner hits the triangle the z-buffer kept.
    face_index, bary, found = _locate_subpixel(rendering.lookup, rendering.triangles_xy, xy)
    return face_index[found], bary[found], score[found]


def _ball_extrema(mesh: FaceMesh, values: NDArray, radius_mm: float, candidates: NDArray, neighbours=None
                  ) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(n,) masks of vertices that are the maximum / minimum of `values` within `radius_mm`.

    `neighbours` {k: (sorted vertices, distances, neighbours)}: the k-nearest query of
    `radius_mm` already made for a superset of the vertices (rows read from it: the same answer)."""
    def test(which: NDArray, k: int) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        k = int(min(k, mesh.vertex_count))
        if neighbours is not None and k in neighbours:
            known, distance, neighbor = neighbours[k]
            rows = np.searchsorted(known, which)
            distance, neighbor = distance[rows], neighbor[rows]
        else:
            distance, neighbor = mesh.kdtree.query(mesh.vertices[which], k=k, distance_upper_bound=radius_mm,
                                                   workers=geometry.query_workers(len(which)))
        neighbor = np.where(np.isfinite(distance), neighbor, which[:, None])
        neighbor_values = values[neighbor]
        mine = values[which]
        return mine >= neighbor_values.max(axis=1), mine <= neighbor_values.min(axis=1)

    # The 12 nearest are among the 64 nearest: most vertices fail already on them, and only the
    # few survivors pay the 64-neighbour query (same answer, ~4x cheaper on dense scans).
    is_max, is_min = test(candidates, 12)
    survivors = np.flatnonzero(is_max | is_min)
    full_max, full_min = test(candidates[survivors], 64)
    is_max[survivors] &= full_max
    is_min[survivors] &= full_min
    return is_max, is_min


def _curvature_extrema(mesh: FaceMesh, curvatures: Curvatures, *, radius_mm: float, min_abs_h: float):
    """Vertices where H or K is a local extremum over a ball, with |H| (or sqrt|K|) significant."""
    interior = np.flatnonzero(~mesh.boundary_vertex_mask & (np.abs(curvatures.H) > 0))
    found, strength = [], []
    root_k = np.sign(curvatures.K) * np.sqrt(np.abs(curvatures.K))
    # the first (12-nearest) ball test of both passes from one query of their vertices' union
    both = np.union1d(*(interior[np.abs(values[interior]) > min_abs_h] for values in (curvatures.H, root_k)))
    neighbours = None
    if len(both):
        k = int(min(12, mesh.vertex_count))
        neighbours = {k: (both, *mesh.kdtree.query(mesh.vertices[both], k=k, distance_upper_bound=radius_mm,
                                                   workers=geometry.query_workers(len(both))))}
    for values in (curvatures.H, root_k):
        significant = interior[np.abs(values[interior]) > min_abs_h]   # only these can qualify
        is_max, is_min = _ball_extrema(mesh, values, radius_mm, significant, neighbours)
        for mask in (is_max, is_min):
            chosen = significant[mask]
            found.append(chosen)
            strength.append(np.abs(values[chosen]))
    vertex = np.concatenate(found)
    score = np.concatenate(strength)
    vertex, first = np.unique(vertex, return_index=True)
    score = score[first]
    return vertex, score / score.max() if score.size else score


def _coarse_to_fine_order(points: NDArray, spacing_mm: float, rng) -> tuple[NDArray, NDArray]:
    """All point indices ordered coarse to fine: first one point per cell of 16 x `spacing_mm`,
    then per cell of 8x, 4x, 2x, 1x, then the rest, each level in random order. Greedy thinning
    in this order gives a maximal spacing set whose every prefix is spread over the whole surface.
    Returns the order and a score falling with the level (1 = coarsest)."""
    order = rng.permutation(len(points))
    shuffled = points[order]
    levels = 5
    level = np.full(len(points), levels, dtype=np.int64)
    low = shuffled.min(axis=0) if len(points) else np.zeros(3)
    for lvl in range(levels - 1, -1, -1):
        cells = np.floor((shuffled - low) / (spacing_mm * 2 ** lvl)).astype(np.int64)
        # the first point of each cell as the row-wise np.unique(axis=0) finds it, with a 1-D sort
        _, first = np.unique(geometry.cell_keys(cells), return_index=True)
        level[first] = np.minimum(level[first], levels - 1 - lvl)
    rank = np.argsort(level, kind="stable")
    return order[rank], 1.0 - level[rank] / levels


def thin_by_priority(points: NDArray, *, min_distance_mm: float, chunk: int = 2048) -> NDArray[np.bool_]:
    """Greedy minimum-spacing selection in the given order, vectorised.

    Row i is kept if no kept row before it lies within `min_distance_mm` (exactly the result of the
    sequential greedy loop, computed by rounds over the conflict pairs).

    Long lists go in chunks of `chunk` rows, in order: a row within `min_distance_mm` of a row
    kept in an earlier chunk is dropped whatever else comes before it, so only the others are
    thinned among themselves (the same selection; on a dense scan most of the fine grid falls near
    the kept points, and the conflict pairs of the whole list are most of the cost).
    """
    n = len(points)
    if n > chunk and min_distance_mm > 0:
        points = np.asarray(points, dtype=np.float64)
        keep = np.zeros(n, dtype=bool)
        keep[:chunk] = _thin_by_priority(points[:chunk], min_distance_mm=min_distance_mm)
        start = chunk
        while start < n:
            stop = min(n, start + chunk)
            rows = np.arange(start, stop)
            kept = points[:start][keep[:start]]
            if len(kept):
                rows = rows[cKDTree(kept).query_ball_point(points[rows], min_distance_mm, return_length=True) == 0]
            keep[rows] = _thin_by_priority(points[rows], min_distance_mm=min_distance_mm)
            start, chunk = stop, 2 * chunk
        return keep
    return _thin_by_priority(points, min_distance_mm=min_distance_mm)


def _thin_by_priority(points: NDArray, *, min_distance_mm: float) -> NDArray[np.bool_]:
    """:func:`thin_by_priority` of one list by rounds over its conflict pairs."""
    n = len(points)
    status = np.zeros(n, dtype=np.int8)                             # 0 open, 1 kept, -1 dropped
    if n == 0 or min_distance_mm <= 0:
        return np.ones(n, dtype=bool)
    pairs = cKDTree(points).query_pairs(min_distance_mm, output_type="ndarray")
    if len(pairs) == 0:
        return np.ones(n, dtype=bool)
    earlier, later = pairs.min(axis=1), pairs.max(axis=1)
    while True:
        open_ = status == 0
        if not open_.any():
            break
        # Dropped: an earlier neighbour is kept.
        hit = np.zeros(n, dtype=bool)
        hit[later[status[earlier] == 1]] = True
        status[open_ & hit] = -1
        # Kept: every earlier neighbour is dropped.
        blocked = np.zeros(n, dtype=bool)
        blocked[later[status[earlier] != -1]] = True
        status[(status == 0) & ~blocked] = 1
    return status == 1


def detect_candidates(mesh: FaceMesh, *, max_candidates: int = 5000, min_distance_mm: float = 3.0,
                      quality_level: float = 0.01, extra_detectors: tuple[str, ...] = ("curvature", "grid"),
                      image_mm_per_pixel: float = 0.5, block_size: int = 5,
                      grid_spacing_mm: float | None = None, curvatures: Curvatures | None = None,
                      curvature_radius_mm: float = 12.0, vertex_mask: NDArray | None = None,
                      view_direction: NDArray | None = None,
                      rng: np.random.Generator | int | None = 0) -> Candidates:
    """Candidate surface points for the landmarks (the input graph's vertices, paper Sec. III-A).

    Detectors, in priority order (the minimum spacing drops the later of two close candidates):

    * ``texture``: Shi-Tomasi corners (``cv2.goodFeaturesToTrack``) of the texture, resampled to
      `image_mm_per_pixel`, mapped to the surface through the UV -> triangle lookup. Pixels no
      triangle covers, and a border of `block_size` pixels around each atlas chart, are skipped.
    * ``render`` (instead of texture, for vertex-coloured meshes): the same on a frontal
      orthographic rendering of the colours (a z-buffered rasterisation whose lookup maps each
      corner back to its triangle).
    * ``curvature``: vertices where H or sign(K) sqrt|K| (from balls of `curvature_radius_mm`) is
      the maximum or minimum over a ball of ``max(min_distance_mm, 0.75 curvature_radius_mm,
      1.5 mean edge)``, with magnitude above 1/100 mm^-1 (nose tip, alar grooves, eye corners).
    * ``grid``: a Poisson-disk-like subsample at `grid_spacing_mm` (default `min_distance_mm`),
      ordered coarse to fine so that the cap still leaves it spread over the surface.

    Image corners are used whenever the mesh has real colour; false colours (``colors_are_false``)
    and meshes without colour get the extra detectors only.

    Parameters
    ----------
    mesh : FaceMesh
    max_candidates : int
        Cap over all detectors (later detectors are cut first, the grid from its finest level).
    min_distance_mm : float
        Minimum Euclidean distance between two candidates.
    quality_level : float
        Shi-Tomasi threshold relative to the strongest corner (OpenCV's `qualityLevel`).
    extra_detectors : tuple of {"curvature", "grid"}
        Detectors besides the image corners.
    image_mm_per_pixel : float
        Resolution of the image the corners are found in (the texture is only ever downsampled).
    block_size : int
        Shi-Tomasi window in pixels (5 px at 0.5 mm = a 2.5 mm window).
    curvatures : Curvatures, optional
        Precomputed curvatures (else computed with `curvature_radius_mm`, the same 12 mm as the
        mu_HK attribute, so a caller that has them already can pass them in).
    vertex_mask : (n,) bool, optional
        Only candidates on triangles with a corner in the mask (e.g. the face region).
    view_direction : (3,) float, optional
        Viewer direction for the ``render`` detector (default: frontal, from the normals).
    rng : Generator, int or None
        Seeds the order of the grid.

    Returns
    -------
    Candidates
        Strongest first within each detector, detectors in priority order.
    """
    unknown = set(extra_detectors) - {"curvature", "grid"}
    if unknown:
        raise ValueError(f"extra_detectors must be among ('curvature', 'grid'), got {sorted(unknown)}")
    rng = np.random.default_rng(rng)
    n = mesh.vertex_count
    allowed_vertex = np.ones(n, dtype=bool) if vertex_mask is None else np.asarray(vertex_mask, dtype=bool)
    if allowed_vertex.shape != (n,):
        raise ValueError(f"vertex_mask must have shape ({n},), got {allowed_vertex.shape}")
    allowed_face = allowed_vertex[mesh.faces].any(axis=1)

    faces, barys, sources, scores = [], [], [], []

    def add(face_index, bary, score, source):
        keep = allowed_face[face_index]
        faces.append(face_index[keep])
        barys.append(bary[keep])
        sources.append(np.full(int(keep.sum()), source))
        scores.append(score[keep])

    image_options = dict(max_corners=max_candidates, quality_level=quality_level,
                         min_distance_mm=min_distance_mm, image_mm_per_pixel=image_mm_per_pixel,
                         block_size=block_size)
    if mesh.color_kind == "texture":
        add(*_texture_corners(mesh, **image_options), "texture")
    elif mesh.color_kind == "vertex":
        add(*_render_corners(mesh, **image_options, view_direction=view_direction), "render")

    vertex_face, vertex_corner = _a_face_of_each_vertex(mesh)
    if "curvature" in extra_detectors:
        if curvatures is None:
            curvatures = principal_curvatures(mesh.vertices, mesh.faces, radius_mm=curvature_radius_mm)
        # Extrema over a ball of the curvature's own scale: a smaller one makes every vertex of a
        # coarse scan an "extremum" of a field that is smooth at that scale.
        extremum_radius = max(min_distance_mm, 0.75 * curvature_radius_mm, 1.5 * mesh.mean_edge_length)
        vertex, score = _curvature_extrema(mesh, curvatures, radius_mm=extremum_radius,
                                           min_abs_h=1.0 / 100.0)
        on_face = vertex_face[vertex] >= 0
        vertex, score = vertex[on_face], score[on_face]
        strongest = np.argsort(-score, kind="stable")
        vertex, score = vertex[strongest], score[strongest]
        add(vertex_face[vertex], np.eye(3)[vertex_corner[vertex]], score, "curvature")
    if "grid" in extra_detectors:
        usable = np.flatnonzero((vertex_face >= 0) & allowed_vertex)
        spacing = min_distance_mm if grid_spacing_mm is None else grid_spacing_mm
        order, score = _coarse_to_fine_order(mesh.vertices[usable], max(spacing, 1e-6), rng)
        vertex = usable[order]
        add(vertex_face[vertex], np.eye(3)[vertex_corner[vertex]], score, "grid")

    face_index = np.concatenate(faces).astype(np.int64) if faces else np.zeros(0, np.int64)
    barycentric = np.concatenate(barys) if barys else np.zeros((0, 3))
    source = np.concatenate(sources) if sources else np.zeros(0, dtype="<U9")
    score = np.concatenate(scores) if scores else np.zeros(0)
    points = mesh.barycentric_to_points(face_index, barycentric)
    kept = np.flatnonzero(thin_by_priority(points, min_distance_mm=min_distance_mm))[:max_candidates]
    face_index, barycentric = face_index[kept], barycentric[kept]
    corner = mesh.faces[face_index, np.argmax(barycentric, axis=1)] if len(kept) else np.zeros(0, np.int64)
    return Candidates(points[kept], corner.astype(np.int64), face_index, barycentric,
                      source[kept].astype("<U9"), score[kept])


def _a_face_of_each_vertex(mesh: FaceMesh) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """For each vertex one triangle using it and its corner there (-1 for unused vertices)."""
    face_of = np.full(mesh.vertex_count, -1, dtype=np.int64)
    corner_of = np.zeros(mesh.vertex_count, dtype=np.int64)
    flat = mesh.faces.ravel()
    face_of[flat] = np.arange(flat.size) // 3
    corner_of[flat] = np.arange(flat.size) % 3
    return face_of, corner_of
