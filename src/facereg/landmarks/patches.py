"""Texture patches around the landmarks: the colour appearance term d_UV over a neighbourhood.

The paper compares the colour mu_UV of single points. After the non-rigid pre-alignment the
model's face already lies on the input's, so the texture *around* each landmark can be compared
instead: both faces are rendered into the same frontal orthographic view (the model deformed onto
the input, per-vertex colours, z-buffered), a square patch of the model image around each
deformed landmark is the template, and its zero-mean normalised cross-correlation (OpenCV
``matchTemplate``, TM_CCOEFF_NORMED) with the input image gives, for every pixel of a search
window, how alike the input's texture is there. d_UV of an input point is ``(1 - NCC) / 2`` at its
pixel (0 = the same texture, 0.5 = unrelated, 1 = inverted); a template with little contrast
(cheek skin) says little, so its d_UV is pulled towards 0.5 in proportion.

A point's colour is shared by everything of that colour nearby (a whole lip, a whole brow); a
patch is not, which is what makes eye and mouth corners and brow ends findable by texture.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.landmarks.candidates import rasterize_triangles


class FrontalView(NamedTuple):
    """An orthographic view: pixel (x right, y down) of a point from its (right, up) coordinates."""

    rotation: NDArray[np.float64]   # (3, 3) columns right, up, forward (unit)
    corner_mm: NDArray[np.float64]  # (2,) (right, up) of pixel (0, 0)'s centre
    mm_per_pixel: float
    shape: tuple[int, int]          # (h, w)

    def pixels(self, points: ArrayLike) -> NDArray[np.float64]:
        """(k, 2) pixel coordinates (x, y) of points (k, 3) mm."""
        local = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ self.rotation
        return np.stack([(local[:, 0] - self.corner_mm[0]) / self.mm_per_pixel,
                         (self.corner_mm[1] - local[:, 1]) / self.mm_per_pixel], axis=1)


def frontal_view(points: ArrayLike, rotation: ArrayLike, *, mm_per_pixel: float = 0.5,
                 margin_mm: float = 5.0) -> FrontalView:
    """The view along `rotation`'s third column framing `points` (k, 3) mm with `margin_mm`."""
    rotation = np.asarray(rotation, dtype=np.float64)
    local = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ rotation
    low = local[:, :2].min(axis=0) - margin_mm
    high = local[:, :2].max(axis=0) + margin_mm
    width = int(np.ceil((high[0] - low[0]) / mm_per_pixel)) + 1
    height = int(np.ceil((high[1] - low[1]) / mm_per_pixel)) + 1
    return FrontalView(rotation, np.array([low[0], high[1]]), float(mm_per_pixel), (height, width))


def render_view(view: FrontalView, vertices: ArrayLike, faces: ArrayLike, values: ArrayLike
                ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Per-vertex `values` (n, c) interpolated into the view (h, w, c); and where a face is seen."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    values = np.asarray(values, dtype=np.float32)
    xy = view.pixels(vertices)
    depth = -(vertices @ view.rotation[:, 2])          # the most forward surface is seen
    lookup = rasterize_triangles(xy[faces], view.shape, depth=depth[faces])
    seen = lookup.face_index >= 0
    image = np.zeros((*view.shape, values.shape[1]), dtype=np.float32)
    corners = faces[lookup.face_index[seen]]
    image[seen] = np.einsum("kj,kjc->kc", lookup.barycentric[seen], values[corners])
    return image, seen


class PatchMaps(NamedTuple):
    """Per landmark, the NCC of its model patch at every pixel of a window of the input view."""

    ncc: NDArray[np.float32]        # (k, 2s+1, 2s+1), NaN where the input was not seen
    centre_px: NDArray[np.int64]    # (k, 2) window centre pixel (x, y) per landmark
    contrast: NDArray[np.float64]   # (k,) 0..1: how much the template's texture says
    view: FrontalView

    def d_uv(self, landmark: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
        """(p,) (1 - NCC) / 2 of `points` (p, 3) for the landmarks `landmark` (p,), mixed towards
        0.5 (no information) for low-contrast templates; 0.5 outside the window."""
        landmark = np.asarray(landmark, dtype=np.int64)
        s = self.ncc.shape[1] // 2
        offset = np.rint(self.view.pixels(points)).astype(np.int64) - self.centre_px[landmark]
        inside = (np.abs(offset) <= s).all(axis=1)
        ncc = np.full(len(landmark), np.nan)
        ncc[inside] = self.ncc[landmark[inside], offset[inside, 1] + s, offset[inside, 0] + s]
        d = np.where(np.isfinite(ncc), (1.0 - np.nan_to_num(ncc)) / 2.0, 0.5)
        weight = self.contrast[landmark]
        return weight * d + (1.0 - weight) * 0.5


def patch_maps(view: FrontalView, model_image: NDArray, model_seen: NDArray, input_image: NDArray,
               input_seen: NDArray, centres: ArrayLike, *, patch_radius_mm: float = 5.0,
               search_radius_mm: float = 10.0, contrast_reference: float = 0.5) -> PatchMaps:
    """NCC maps of the model patches (centred on `centres` (k, 3) mm in `model_image`) over
    windows of `input_image` around the same pixels.

    Images are (h, w, c) float32 of the same `view`. `contrast_reference` is the template standard
    deviation (in the images' units, averaged over channels) above which a template counts fully.
    """
    import cv2

    half = max(1, int(round(patch_radius_mm / view.mm_per_pixel)))
    search = max(1, int(round(search_radius_mm / view.mm_per_pixel)))
    pad = half + search
    channels = model_image.shape[2]
    # Unseen pixels take the mean colour of what is seen (no texture there, no correlation).
    def filled(image, seen):
        mean = image[seen].mean(axis=0) if seen.any() else np.zeros(channels, np.float32)
        out = np.where(seen[..., None], image, mean).astype(np.float32)
        return cv2.copyMakeBorder(out, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=[float(v) for v in mean])

    model_padded, input_padded = filled(model_image, model_seen), filled(input_image, input_seen)
    seen_padded = np.pad(input_seen, pad, constant_values=False)
    centre_px = np.rint(view.pixels(centres)).astype(np.int64)
    height, width = view.shape
    k = len(centre_px)
    size = 2 * search + 1
    ncc = np.full((k, size, size), np.nan, dtype=np.float32)
    contrast = np.zeros(k)
    for m, (x, y) in enumerate(centre_px):
        if not (0 <= x < width and 0 <= y < height):
            continue
        cx, cy = x + pad, y + pad
        template = model_padded[cy - half:cy + half + 1, cx - half:cx + half + 1]
        window = input_padded[cy - pad:cy + pad + 1, cx - pad:cx + pad + 1]
        spread = float(template.reshape(-1, channels).std(axis=0).mean())
        if spread < 1e-4:   # flat (float32 rounding): no texture to match
            continue
        contrast[m] = min(1.0, spread / contrast_reference)
        score = cv2.matchTemplate(window, template, cv2.TM_CCOEFF_NORMED)   # (size, size)
        visible = seen_padded[cy - search:cy + search + 1, cx - search:cx + search + 1]
        ncc[m] = np.where(visible, score, np.nan)
    return PatchMaps(ncc, centre_px, contrast, view)
