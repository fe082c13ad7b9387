"""A shared UV layout for the registered topology, and textures baked into it from each scan.

Every registered face gets the same UVs: each fine vertex's position in its base triangle, laid
out on the schematic frontal face (:func:`facereg.schemes.schematic_ibug68_mm`), which no base
triangle folds over. The scan's photo is baked into that layout: every texel is a point of a
registered triangle; its colour is read from the scan triangle closest to it, through that
triangle's own UVs (or, when the triangle's three corners lie on the scan in one UV chart, at the
scan UV interpolated from its corners' scan points: nearly the same texture point, without a
closest-point query per texel). This is why the registered mesh carries its photo even when the scan's
texture is an atlas of several photos: per-vertex UVs into such an atlas would interpolate across
chart seams (a black or smeared line through the face), while a per-texel lookup never does.
Because the layout is shared, baked textures of different scans are pixel-aligned: they can be
averaged, compared or swapped between faces.
"""

from __future__ import annotations

import hashlib
import importlib.util
from functools import cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from facereg import geometry
from facereg.mesh import FaceMesh
from facereg.registration.layout_cache import cached_layout, layout_key

_MARGIN = 0.02   # fraction of the texture left empty at each side (room for bilinear filtering)
_BAKE_CHUNK = 1 << 17   # texels per closest-point query


def _shared_uv(base, topology) -> NDArray[np.float64]:
    corners = base.schematic_layout()[base.triangles[topology.vertex_parent_face]]
    planar = np.einsum("nj,njd->nd", topology.vertex_barycentric, corners)
    low, high = planar.min(axis=0), planar.max(axis=0)
    scale = (1.0 - 2 * _MARGIN) / float((high - low).max())
    centre = 0.5 - scale * 0.5 * (low + high)
    return planar * scale + centre


def shared_uv(base, topology) -> NDArray[np.float64]:
    """(n, 2) UVs in [0, 1] (v up) of every fine vertex of `topology`, the same for every scan.

    Computed once per (base, levels) and kept in memory and in the layout cache
    (:mod:`facereg.registration.layout_cache`); the returned array is read-only.
    """
    key = layout_key("uv", np.asarray(base.triangles), tuple(map(str, base.point_names)),
                     repr(base.point_weights), str(base.scheme), np.asarray(topology.vertex_parent_face),
                     np.asarray(topology.vertex_barycentric))
    n = len(topology.vertex_parent_face)
    arrays = cached_layout(key, ("uv",), lambda: {"uv": _shared_uv(base, topology)},
                           check=lambda a: a["uv"].shape == (n, 2) and a["uv"].dtype == np.float64)
    return arrays["uv"]


@cache
def _rasterizer_fingerprint() -> str:
    """Bytes of the module whose rasteriser fills the texel tables: a change there rebuilds them."""
    spec = importlib.util.find_spec("facereg.landmarks.candidates")
    try:
        return hashlib.blake2b(Path(spec.origin).read_bytes(), digest_size=12).hexdigest()
    except (OSError, TypeError, AttributeError):
        return "unknown"


def _build_raster(uv: NDArray, faces: NDArray, size: int) -> dict:
    from scipy import ndimage

    from facereg.landmarks.candidates import rasterize_triangles

    pixels = np.column_stack([uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5])
    lookup = rasterize_triangles(pixels[faces], (size, size))
    covered = lookup.face_index >= 0
    # Uncovered texels take the colour of the nearest covered one (computed once, applied per scan).
    _, (rows, cols) = ndimage.distance_transform_edt(~covered, return_indices=True)
    return {"covered": covered, "face_index": lookup.face_index[covered],
            "barycentric": lookup.barycentric[covered], "fill": (rows * size + cols).astype(np.int32).ravel()}


def _uv_raster(uv: NDArray, faces: NDArray, size: int):
    """Covered texels, their triangle and barycentric coordinates, and the nearest covered texel of
    every texel; computed once per layout (memory and disk), since every scan registered in one
    topology has the same UVs and faces."""
    key = layout_key("texels", np.ascontiguousarray(uv, dtype=np.float64), np.ascontiguousarray(faces, dtype=np.int64),
                     int(size), _rasterizer_fingerprint())
    m = len(faces)

    def consistent(a) -> bool:
        k = int(a["covered"].sum())
        return (a["covered"].shape == (size, size) and a["covered"].dtype == bool
                and a["face_index"].shape == (k,) and a["barycentric"].shape == (k, 3)
                and a["fill"].shape == (size * size,)
                and (k == 0 or (0 <= int(a["face_index"].min()) and int(a["face_index"].max()) < m))
                and (size == 0 or (0 <= int(a["fill"].min()) and int(a["fill"].max()) < size * size)))

    arrays = cached_layout(key, ("covered", "face_index", "barycentric", "fill"),
                           lambda: _build_raster(uv, faces, size), check=consistent)
    # Barycentric coordinates as stored (float32): the bake widens only the texels it queries.
    return arrays["covered"], arrays["face_index"], arrays["barycentric"], arrays["fill"]


def uv_charts(scan: FaceMesh) -> NDArray[np.int64]:
    """(m,) chart of every scan triangle: triangles sharing a UV corner are in one chart (a texture
    atlas's separate photos, or the two sides of a UV seam, are different charts)."""
    face_uv = np.asarray(scan.face_uv, dtype=np.int64)
    edges = np.concatenate([face_uv[:, [0, 1]], face_uv[:, [1, 2]]])
    return geometry.graph_component_roots(edges, len(scan.uv))[face_uv[:, 0]]


def _interpolable_faces(faces: NDArray, scan: FaceMesh, scan_face: NDArray, on_scan: NDArray) -> NDArray[np.bool_]:
    """(m,) registered triangles whose corners all lie on the scan in one UV chart."""
    charts = uv_charts(scan)
    corner_chart = charts[np.asarray(scan_face, dtype=np.int64)][faces]
    ok = (np.all(np.asarray(on_scan, dtype=bool)[faces], axis=1)
          & (corner_chart[:, 0] == corner_chart[:, 1]) & (corner_chart[:, 1] == corner_chart[:, 2]))
    return ok


def _texture_words(texture: NDArray) -> NDArray[np.uint32]:
    """(h * w,) one 32-bit word per pixel of `texture` (h, w, 3) uint8: its RGB bytes and a zero."""
    height, width = texture.shape[:2]
    words = np.zeros((height * width, 4), dtype=np.uint8)
    words[:, :3] = texture.reshape(height * width, -1)[:, :3]
    return words.view(np.uint32).ravel()


def _sample_bilinear(texture: NDArray, uv: NDArray, *, words: NDArray | None = None) -> NDArray[np.uint8]:
    """(k, 3) uint8 bilinear colour of `texture` (h, w, 3) uint8 at `uv` (k, 2) in [0, 1] (v up),
    clamped to the border: :func:`facereg.geometry.sample_texture` rounded to bytes, in float32
    (the weights lose nothing a byte keeps). `words` : ``_texture_words(texture)`` when the caller
    samples the same texture several times."""
    height, width = texture.shape[:2]
    x = np.clip(uv[:, 0], 0.0, 1.0) * np.float32(width - 1)
    y = (1.0 - np.clip(uv[:, 1], 0.0, 1.0)) * np.float32(height - 1)
    x0 = np.clip(x.astype(np.int64), 0, max(width - 2, 0))
    y0 = np.clip(y.astype(np.int64), 0, max(height - 2, 0))
    fx = (x - x0)[:, None]
    fy = (y - y0)[:, None]
    # One 32-bit word per pixel: a texel's four neighbours are four 1-d gathers (np.take on words
    # is several times faster than gathering rows of bytes).
    words = _texture_words(texture) if words is None else words
    at = y0 * width + x0
    right = 1 if width > 1 else 0
    down = width if height > 1 else 0

    def texel(index):
        return np.take(words, index).view(np.uint8).reshape(-1, 4)[:, :3]

    # The same operations in the same order as ``t00 * (1 - fx) + t01 * fx`` etc., accumulated in
    # place (fewer (k, 3) float64 temporaries; the same bits).
    gx, gy = 1 - fx, 1 - fy
    top = texel(at) * gx
    top += texel(at + right) * fx
    bottom = texel(at + down) * gx
    bottom += texel(at + down + right) * fx
    top *= gy
    bottom *= fy
    top += bottom
    np.rint(top, out=top)
    np.clip(top, 0, 255, out=top)
    return top.astype(np.uint8)


def bake_texture(vertices: NDArray, faces: NDArray, uv: NDArray, scan: FaceMesh, *,
                 size: int = 1024, scan_face: NDArray | None = None, scan_barycentric: NDArray | None = None,
                 on_scan: NDArray | None = None) -> NDArray[np.uint8] | None:
    """(size, size, 3) texture for a mesh with per-vertex `uv`, read from `scan`'s real colour.

    Parameters
    ----------
    vertices : (n, 3) float
        Registered vertices (mm), on or near `scan`'s surface.
    faces : (m, 3) int
    uv : (n, 2) float
        Per-vertex UVs in [0, 1], v up.
    scan : FaceMesh
        The scan with its texture or vertex colours; None is returned when it has no real colour.
    size : int
        Texture width and height in pixels.
    scan_face, scan_barycentric, on_scan : (n,) int, (n, 3) float, (n,) bool, optional
        Where each vertex lies on the scan (a :class:`~facereg.registration.subdivide.Registration`'s
        ``scan_face``, ``scan_barycentric`` and ``on_scan_mask``). With them, a textured scan's
        texels inside a triangle whose three corners are on the scan in one UV chart read the scan
        texture at the UV interpolated from its corners' scan UVs (a few ms) instead of at their
        closest scan point (an AABB query per texel, ~2 s per megapixel); the two agree to a
        scan texel or so (james at 1024 px: mean 0.57/255, 99th percentile 5/255, differences at
        sharp edges of the photo; tests/registration/test_bake.py). Other texels (a corner off the
        scan, corners across a UV chart seam) keep the closest-point lookup.
    """
    if not scan.has_real_color:
        return None
    covered, face_index, bary, fill = _uv_raster(uv, faces, size)
    colors = np.empty((len(face_index), 3), dtype=np.uint8)
    pending = None   # every texel unless the fast path below takes some
    if (scan_face is not None and scan_barycentric is not None and on_scan is not None
            and scan.color_kind == "texture" and len(scan_face) == len(vertices)
            and (len(scan_face) == 0 or 0 <= int(np.min(scan_face)) <= int(np.max(scan_face)) < scan.face_count)):
        interpolable = _interpolable_faces(faces, scan, scan_face, on_scan)[face_index]
        fast = np.flatnonzero(interpolable)
        pending = np.flatnonzero(~interpolable)
        scan_uv = np.einsum("kj,kjd->kd", np.asarray(scan_barycentric, dtype=np.float64),
                            scan.uv[scan.face_uv[np.asarray(scan_face, dtype=np.int64)]])
        corner_uv = scan_uv[faces].astype(np.float32)
        words = _texture_words(scan.texture)   # once, not per chunk
        for start in range(0, len(fast), _BAKE_CHUNK):
            part = fast[start:start + _BAKE_CHUNK]
            texel_uv = np.einsum("kj,kjd->kd", bary[part].astype(np.float32, copy=False), corner_uv[face_index[part]])
            colors[part] = _sample_bilinear(scan.texture, texel_uv, words=words)
    # Queried triangle by triangle rather than row by row: consecutive queries then fall in the
    # same part of the scan's AABB tree (~15% faster; each texel's answer is the same in any order).
    if pending is None:
        pending = np.arange(len(face_index))
    order = pending[np.argsort(face_index[pending], kind="stable")]
    # In chunks: every texel is independent, and the closest-point and barycentric temporaries of
    # a million texels at once would add ~300 MB to the peak.
    for start in range(0, len(order), _BAKE_CHUNK):
        part = order[start:start + _BAKE_CHUNK]
        points = np.einsum("kj,kjd->kd", bary[part].astype(np.float64), vertices[faces[face_index[part]]])
        closest = scan.closest_points(points)
        rgb = scan.surface_rgb(closest.face_index, closest.barycentric)
        colors[part] = np.clip(np.round(rgb * 255.0), 0, 255)
    # Quantised per covered texel before the fill (the fill only copies texels, so the bytes are
    # those of quantising the filled image), which moves bytes instead of float64 triples, as one
    # 32-bit word per texel (a 1-d gather of words is several times faster than one of 3-byte rows).
    padded = np.zeros((len(colors), 4), dtype=np.uint8)
    padded[:, :3] = colors
    image = np.zeros(size * size, dtype=np.uint32)
    image[covered.ravel()] = padded.view(np.uint32).ravel()
    # Fill uncovered texels with the nearest covered colour, so filtering at triangle borders and
    # at the layout's edge never pulls in black.
    out = np.empty((size, size, 3), dtype=np.uint8)
    out.reshape(size * size, 3)[:] = np.take(image, fill).view(np.uint8).reshape(size * size, 4)[:, :3]
    return out
