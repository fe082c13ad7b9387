"""A shared UV layout for the registered topology, and textures baked into it from each scan.

Every registered face gets the same UVs: each fine vertex's position in its base triangle, laid
out on the schematic frontal face (:func:`facereg.schemes.schematic_ibug68_mm`), which no base
triangle folds over. The scan's photo is baked into that layout: every texel is a point of a
registered triangle; its colour is read from the scan triangle closest to it, through that
triangle's own UVs. This is why the registered mesh carries its photo even when the scan's
texture is an atlas of several photos: per-vertex UVs into such an atlas would interpolate across
chart seams (a black or smeared line through the face), while a per-texel lookup never does.
Because the layout is shared, baked textures of different scans are pixel-aligned: they can be
averaged, compared or swapped between faces.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from facereg.landmarks.candidates import rasterize_triangles
from facereg.mesh import FaceMesh

_MARGIN = 0.02   # fraction of the texture left empty at each side (room for bilinear filtering)


def shared_uv(base, topology) -> NDArray[np.float64]:
    """(n, 2) UVs in [0, 1] (v up) of every fine vertex of `topology`, the same for every scan."""
    corners = base.schematic_layout()[base.triangles[topology.vertex_parent_face]]
    planar = np.einsum("nj,njd->nd", topology.vertex_barycentric, corners)
    low, high = planar.min(axis=0), planar.max(axis=0)
    scale = (1.0 - 2 * _MARGIN) / float((high - low).max())
    centre = 0.5 - scale * 0.5 * (low + high)
    return planar * scale + centre


_RASTER_CACHE: dict = {}


def _uv_raster(uv: NDArray, faces: NDArray, size: int):
    """Covered texels, their triangle and barycentric coordinates; cached, since every scan
    registered in one topology has the same UVs and faces (the rasterisation is shared)."""
    key = (hash(np.ascontiguousarray(uv).tobytes()), hash(np.ascontiguousarray(faces).tobytes()), size)
    if key not in _RASTER_CACHE:
        pixels = np.column_stack([uv[:, 0] * size - 0.5, (1.0 - uv[:, 1]) * size - 0.5])
        lookup = rasterize_triangles(pixels[faces], (size, size))
        covered = lookup.face_index >= 0
        _RASTER_CACHE.clear()   # one topology at a time is the common case; keep memory bounded
        _RASTER_CACHE[key] = (covered, lookup.face_index[covered], lookup.barycentric[covered].astype(np.float64))
    return _RASTER_CACHE[key]


def bake_texture(vertices: NDArray, faces: NDArray, uv: NDArray, scan: FaceMesh, *,
                 size: int = 1024) -> NDArray[np.uint8] | None:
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
    """
    if not scan.has_real_color:
        return None
    covered, face_index, bary = _uv_raster(uv, faces, size)
    points = np.einsum("kj,kjd->kd", bary, vertices[faces[face_index]])
    closest = scan.closest_points(points)
    colors = scan.surface_rgb(closest.face_index, closest.barycentric)
    image = np.zeros((size, size, 3), dtype=np.float64)
    image[covered] = colors
    # Fill uncovered texels with the nearest covered colour, so filtering at triangle borders and
    # at the layout's edge never pulls in black.
    _, (rows, cols) = ndimage.distance_transform_edt(~covered, return_indices=True)
    image = image[rows, cols]
    return np.clip(np.round(image * 255.0), 0, 255).astype(np.uint8)
