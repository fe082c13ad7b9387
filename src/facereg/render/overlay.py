"""Pictures with points drawn over rendered meshes (landmarks, errors)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from PIL import Image, ImageDraw

from facereg.render.raster import fit_camera, project_points, render_mesh


def render_with_points(vertices: ArrayLike, faces: ArrayLike, point_sets: list[tuple[ArrayLike, tuple]], *,
                       size: int = 512, yaw_deg: float = 0.0, pitch_deg: float = 0.0,
                       radius_px: float = 3.0, lines: list[tuple[ArrayLike, ArrayLike, tuple]] | None = None,
                       fit_to: ArrayLike | None = None, **render_options) -> NDArray[np.uint8]:
    """Render a mesh and draw each point set (k, 3) mm as dots of an RGB colour on top.

    `lines` are (start (k, 3), end (k, 3), colour) segments, e.g. from a prediction to its truth.
    `fit_to` (points, mm) frames the camera on those points instead of the whole mesh.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    framing = vertices if fit_to is None else np.asarray(fit_to, dtype=np.float64)
    camera = fit_camera(framing, yaw_deg=yaw_deg, pitch_deg=pitch_deg, margin=1.25 if fit_to is not None else 1.02)
    image = Image.fromarray(render_mesh(vertices, faces, camera=camera, size=size, **render_options))
    draw = ImageDraw.Draw(image)
    for start, end, color in lines or []:
        a, _ = project_points(start, camera, size=size)
        b, _ = project_points(end, camera, size=size)
        for p, q in zip(a, b):
            draw.line([tuple(p), tuple(q)], fill=tuple(color), width=1)
    for points, color in point_sets:
        pixels, depth = project_points(points, camera, size=size)
        for (x, y), d in zip(pixels, depth):
            if np.isfinite(d):
                draw.ellipse([x - radius_px, y - radius_px, x + radius_px, y + radius_px], fill=tuple(color),
                             outline=(0, 0, 0))
    return np.asarray(image)


def render_landmark_errors(vertices: ArrayLike, faces: ArrayLike, points: ArrayLike, errors_mm: ArrayLike, *,
                           vmax_mm: float | None = None, size: int = 512, yaw_deg: float = 0.0,
                           pitch_deg: float = 0.0, colormap: str = "magma_r", **render_options) -> NDArray[np.uint8]:
    """Render a face and draw each landmark (k, 3) mm as a dot coloured and sized by its error.

    `errors_mm` (k,) (nan: not drawn). Colours run from 0 to `vmax_mm` (default: the largest error,
    at least 5 mm) on a matplotlib `colormap`; a colour bar is drawn at the right edge.
    """
    from matplotlib import colormaps

    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    errors = np.asarray(errors_mm, dtype=np.float64).ravel()
    if len(errors) != len(points):
        raise ValueError(f"{len(points)} points but {len(errors)} errors")
    finite = np.isfinite(errors)
    vmax = float(vmax_mm) if vmax_mm is not None else max(5.0, float(errors[finite].max()) if finite.any() else 5.0)
    cmap = colormaps[colormap]
    vertices = np.asarray(vertices, dtype=np.float64)
    camera = fit_camera(vertices, yaw_deg=yaw_deg, pitch_deg=pitch_deg, margin=1.02)
    image = Image.fromarray(render_mesh(vertices, faces, camera=camera, size=size, **render_options))
    draw = ImageDraw.Draw(image)
    pixels, depth = project_points(points, camera, size=size)
    scale = size / 512.0
    for (x, y), d, e in sorted(zip(pixels, depth, errors), key=lambda item: np.nan_to_num(item[2])):
        if not (np.isfinite(d) and np.isfinite(e)):
            continue
        radius = scale * (3.0 + 6.0 * min(e, vmax) / vmax)
        color = tuple(int(255 * c) for c in cmap(min(e, vmax) / vmax)[:3])
        draw.ellipse([x - radius, y - radius, x + radius, y + radius], fill=color, outline=(0, 0, 0))
    # Colour bar: 0 at the bottom, vmax at the top.
    top, bottom, left = int(0.15 * size), int(0.85 * size), size - int(0.06 * size)
    for row in range(top, bottom):
        value = (bottom - row) / max(bottom - top, 1)
        draw.line([(left, row), (left + int(0.025 * size), row)], fill=tuple(int(255 * c) for c in cmap(value)[:3]))
    draw.text((left - int(0.05 * size), top - int(0.04 * size)), f"{vmax:.0f} mm", fill=(20, 20, 20))
    draw.text((left - int(0.02 * size), bottom + 4), "0", fill=(20, 20, 20))
    return np.asarray(image)
