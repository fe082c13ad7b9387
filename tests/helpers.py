"""Small synthetic meshes for tests (analytic truth, no files needed)."""

from __future__ import annotations

import numpy as np

from facereg.mesh import FaceMesh


def _grid_faces(n: int) -> np.ndarray:
    """(2 (n-1)^2, 3) triangles of an n x n grid of vertices in row-major order."""
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])


def flat_grid(n: int, size_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """(vertices (n*n, 3), faces) of a flat n x n grid in z = 0, centred, `size_mm` wide."""
    u, v = np.meshgrid(np.linspace(-0.5, 0.5, n), np.linspace(-0.5, 0.5, n))
    vertices = np.stack([u * size_mm, v * size_mm, np.zeros_like(u)], axis=-1).reshape(-1, 3)
    return vertices, _grid_faces(n)


def grid_mesh(n: int = 20, size_mm: float = 150.0, *, textured: bool = True, seam: bool = True,
              rng: int = 0) -> FaceMesh:
    """A wavy n x n grid, face-sized, with per-corner UVs (a seam down the middle) and a texture."""
    generator = np.random.default_rng(rng)
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    vertices = np.stack([(u - 0.5) * size_mm, (v - 0.5) * size_mm,
                         10 * np.sin(3 * u) * np.cos(2 * v)], axis=-1).reshape(-1, 3)
    faces = _grid_faces(n)
    if not textured:
        return FaceMesh(vertices, faces)
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    face_uv = faces.copy()
    if seam:
        # Faces right of the middle column use a second copy of the UVs: two UVs per seam vertex.
        right = vertices[faces].mean(axis=1)[:, 0] > 0
        uv = np.concatenate([uv, uv * 0.5 + 0.25])
        face_uv[right] += n * n
    texture = generator.integers(0, 256, size=(32, 48, 3), dtype=np.uint8)
    return FaceMesh(vertices, faces, uv=uv, face_uv=face_uv, texture=texture)
