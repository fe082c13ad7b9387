"""Per-vertex colour: texture sampling, smoothing against texture noise, colour spaces, None cases."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.attributes.color import surface_colors, texture_mm_per_pixel, vertex_colors
from facereg.mesh import FaceMesh


def _textured_plane(texture, size_mm=50.0, spacing_mm=2.0):
    xs = np.arange(0.0, size_mm + 1e-9, spacing_mm)
    x, y = np.meshgrid(xs, xs)
    vertices = np.stack([x, y, np.zeros_like(x)], -1).reshape(-1, 3)
    n = len(xs)
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return FaceMesh(vertices, faces, uv=vertices[:, :2] / size_mm, face_uv=faces, texture=texture)


def test_constant_texture_gives_its_colour_and_texel_size():
    mesh = _textured_plane(np.full((500, 500, 3), (200, 100, 50), np.uint8))
    rgb = vertex_colors(mesh)
    assert rgb.shape == (mesh.vertex_count, 3)
    assert np.allclose(rgb, np.array([200, 100, 50]) / 255.0, atol=1e-9)
    assert texture_mm_per_pixel(mesh) == pytest.approx(0.1, rel=0.01)
    lab = vertex_colors(mesh, space="lab")
    assert lab.min() >= 0 and lab.max() <= 1 and not np.allclose(lab, rgb)


def test_smoothing_suppresses_texture_noise():
    rng = np.random.default_rng(3)
    texture = np.clip(128 + rng.normal(0, 40, (500, 500, 3)), 0, 255).astype(np.uint8)
    mesh = _textured_plane(texture)
    raw = vertex_colors(mesh, smooth_radius_mm=0.0)
    smooth = vertex_colors(mesh, smooth_radius_mm=1.5)
    assert smooth.std() < 0.25 * raw.std()
    assert abs(smooth.mean() - raw.mean()) < 0.01


def test_white_in_lab():
    mesh = _textured_plane(np.full((100, 100, 3), 255, np.uint8))
    assert np.allclose(vertex_colors(mesh, space="lab"), [1.0, 0.5, 0.5], atol=0.01)


def test_false_or_missing_colour_gives_none_and_vertex_colours_are_averaged():
    mesh = _textured_plane(np.zeros((10, 10, 3), np.uint8))
    bare = FaceMesh(mesh.vertices, mesh.faces)
    assert vertex_colors(bare) is None
    colours = np.zeros((mesh.vertex_count, 3), np.uint8)
    colours[0] = 255
    false = FaceMesh(mesh.vertices, mesh.faces, vertex_colors=colours, colors_are_false=True)
    assert vertex_colors(false) is None and surface_colors(false, [0], [[1, 0, 0]]) is None
    real = FaceMesh(mesh.vertices, mesh.faces, vertex_colors=colours)
    assert vertex_colors(real, smooth_radius_mm=0.0)[0, 0] == 1.0
    averaged = vertex_colors(real, smooth_radius_mm=2.5)   # vertex 0 and its 2 grid neighbours
    assert averaged[0, 0] == pytest.approx(1.0 / 3.0)


def test_surface_colors_match_vertex_colors_at_corners():
    rng = np.random.default_rng(8)
    mesh = _textured_plane(rng.integers(0, 255, (200, 200, 3), dtype=np.uint8))
    face = np.arange(10)
    at_corner = surface_colors(mesh, face, np.tile([1.0, 0.0, 0.0], (10, 1)), smooth_radius_mm=0.0)
    assert np.allclose(at_corner, vertex_colors(mesh, smooth_radius_mm=0.0)[mesh.faces[face, 0]])
