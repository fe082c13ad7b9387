"""Per-vertex colour, the paper's mu_UV attribute (Sec. III-A.1), robust to texture noise.

Colour comes from the texture through the UVs, or from real vertex colours; a mesh whose colours
are a false-colour map (``colors_are_false``, e.g. the menpo3d template) or that has none gives
``None``, and the appearance distance then relies on curvature alone.

Smoothing: the texture is blurred with a Gaussian of ``smooth_radius_mm / 2`` (converted to
pixels with the mesh's own texel size) before sampling, so one pore, hair or JPEG block does not
decide a vertex's colour; vertex colours are averaged over a ball of ``smooth_radius_mm``.

Colour space: ``"rgb"`` as in the paper, or ``"lab"`` (CIELab, D65, scaled to [0, 1] per channel
as ``L / 100, (a + 128) / 255, (b + 128) / 255``), where Euclidean distance follows perceived
difference and brightness (L) is one channel, less mixed with hue by shading.

Measured on james.obj (68 landmarks; colour change over a 2 mm step divided by the median colour
difference between landmarks, lower = steadier): rgb 0.235 / 0.177 / 0.142 and lab 0.236 / 0.175 /
0.152 at smoothing 0 / 1.5 / 3 mm. The spaces tie, so RGB (the paper's) is the default, with
1.5 mm smoothing (3 mm is steadier still but starts to merge eye corners with the skin).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike, NDArray

from facereg import geometry
from facereg.mesh import FaceMesh

COLOR_SPACES = ("rgb", "lab")


def texture_mm_per_pixel(mesh: FaceMesh) -> float:
    """Mean texel size in mm: sqrt(surface area / textured pixel area); nan without texture."""
    if not mesh.has_texture:
        return float("nan")
    height, width = mesh.texture.shape[:2]
    uv = mesh.uv[mesh.face_uv] * [width, height]                    # (m, 3, 2) pixels
    e1, e2 = uv[:, 1] - uv[:, 0], uv[:, 2] - uv[:, 0]
    pixel_area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
    surface_area = mesh.face_areas.sum()
    return float(np.sqrt(surface_area / pixel_area)) if pixel_area > 0 else float("nan")


def smoothed_texture(mesh: FaceMesh, *, smooth_radius_mm: float) -> NDArray[np.uint8]:
    """The texture blurred with a Gaussian of sigma = smooth_radius_mm / 2 (in mm on the face)."""
    import cv2

    sigma_px = 0.5 * smooth_radius_mm / texture_mm_per_pixel(mesh)
    if not np.isfinite(sigma_px) or sigma_px < 0.3:
        return mesh.texture
    return cv2.GaussianBlur(np.ascontiguousarray(mesh.texture), (0, 0), sigmaX=sigma_px)


def _to_space(rgb: NDArray, space: str) -> NDArray[np.float64]:
    if space == "rgb":
        return rgb
    if space == "lab":
        import cv2

        lab = cv2.cvtColor(rgb.astype(np.float32).reshape(-1, 1, 3), cv2.COLOR_RGB2Lab).reshape(-1, 3)
        return ((lab + [0.0, 128.0, 128.0]) / [100.0, 255.0, 255.0]).astype(np.float64)
    raise ValueError(f"space must be one of {COLOR_SPACES}, got {space!r}")


def vertex_colors(mesh: FaceMesh, *, smooth_radius_mm: float = 1.5, space: str = "rgb"
                  ) -> NDArray[np.float64] | None:
    """Real colour per vertex, (n, 3) float in [0, 1]; None for false or missing colour.

    Parameters
    ----------
    mesh : FaceMesh
        Textured (UVs + image) or vertex-coloured mesh, mm.
    smooth_radius_mm : float
        Size of the neighbourhood averaged (0 = raw texel / vertex colour).
    space : {"rgb", "lab"}
        Colour space of the result (see the module docstring).
    """
    kind = mesh.color_kind
    if kind not in ("texture", "vertex") or smooth_radius_mm <= 0:
        raw = mesh.vertex_rgb                       # read-only cache: hand back a fresh copy
        return None if raw is None else _to_space(raw.copy(), space)
    if kind == "texture":
        uv = np.nan_to_num(mesh.vertex_uv, nan=0.0)
        texture = smoothed_texture(mesh, smooth_radius_mm=smooth_radius_mm)
        rgb = geometry.sample_texture(texture, uv)
    else:
        rgb = _ball_average(mesh, mesh.vertex_rgb, smooth_radius_mm)
    return _to_space(rgb, space)


def surface_colors(mesh: FaceMesh, face_index: ArrayLike, barycentric: ArrayLike, *,
                   smooth_radius_mm: float = 1.5, space: str = "rgb") -> NDArray[np.float64] | None:
    """Real colour at surface points (triangle (k,) + barycentric (k, 3)), (k, 3); None as above."""
    face_index = np.asarray(face_index, dtype=np.int64).ravel()
    barycentric = np.asarray(barycentric, dtype=np.float64).reshape(-1, 3)
    kind = mesh.color_kind
    if kind not in ("texture", "vertex") or smooth_radius_mm <= 0:
        rgb = mesh.surface_rgb(face_index, barycentric)
        return None if rgb is None else _to_space(rgb, space)
    if kind == "texture":
        uv = np.einsum("kj,kjd->kd", barycentric, mesh.uv[mesh.face_uv[face_index]])
        rgb = geometry.sample_texture(smoothed_texture(mesh, smooth_radius_mm=smooth_radius_mm), uv)
    else:
        per_vertex = vertex_colors(mesh, smooth_radius_mm=smooth_radius_mm, space="rgb")
        rgb = np.einsum("kj,kjd->kd", barycentric, per_vertex[mesh.faces[face_index]])
    return _to_space(rgb, space)


def _ball_average(mesh: FaceMesh, values: NDArray, radius_mm: float) -> NDArray[np.float64]:
    """Mean of `values` (n, c) over the vertices within `radius_mm` of each vertex."""
    pairs = mesh.kdtree.query_pairs(radius_mm, output_type="ndarray")
    n = mesh.vertex_count
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    adjacency = scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    counts = np.bincount(rows, minlength=n)[:, None]
    return (adjacency @ np.asarray(values, dtype=np.float64)) / counts
