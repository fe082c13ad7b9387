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
