"""Texture patches (d_UV over a neighbourhood): rendering into a frontal view and NCC maps."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.landmarks.patches import frontal_view, patch_maps, render_view


def _plane(n: int = 121, size_mm: float = 60.0, *, z: float = 0.0):
    """A flat n x n grid in the x-y plane at height z, facing +z; (vertices, faces, (u, v))."""
    u, v = np.meshgrid(np.linspace(-size_mm / 2, size_mm / 2, n), np.linspace(-size_mm / 2, size_mm / 2, n))
    vertices = np.stack([u, v, np.full_like(u, z)], axis=-1).reshape(-1, 3)
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return vertices, faces


def _texture(points: np.ndarray, shift=(0.0, 0.0)) -> np.ndarray:
    """A smooth random-looking colour field (n, 3) of x, y (mm), moved by `shift`."""
    x, y = points[:, 0] - shift[0], points[:, 1] - shift[1]
    return np.stack([np.sin(0.9 * x) * np.cos(0.5 * y), np.sin(0.4 * x + 0.7 * y), np.cos(0.6 * x - 0.3 * y)], axis=1)


FRONT = np.eye(3)    # right = +x, up = +y, forward = +z


def test_view_pixels_follow_right_and_up():
    view = frontal_view(np.array([[-10.0, -10.0, 0.0], [10.0, 10.0, 0.0]]), FRONT, mm_per_pixel=0.5, margin_mm=0.0)
    assert view.shape == (41, 41)
    pixels = view.pixels(np.array([[-10.0, 10.0, 5.0], [10.0, -10.0, 0.0], [0.0, 0.0, 0.0]]))
    np.testing.assert_allclose(pixels, [[0, 0], [40, 40], [20, 20]], atol=1e-9)


def test_render_sees_the_front_surface_only():
    front_v, front_f = _plane(z=5.0)
    back_v, back_f = _plane(z=-5.0)
    vertices = np.concatenate([back_v, front_v])
    faces = np.concatenate([back_f, front_f + len(back_v)])
    values = np.concatenate([np.zeros((len(back_v), 1)), np.ones((len(front_v), 1))])
    view = frontal_view(front_v, FRONT, mm_per_pixel=0.5, margin_mm=-1.0)
    image, seen = render_view(view, vertices, faces, values)
    assert seen.all()
    np.testing.assert_allclose(image[..., 0], 1.0, atol=1e-6)


@pytest.mark.parametrize("shift", [(0.0, 0.0), (2.0, -1.5), (-3.5, 3.0)])
def test_ncc_peaks_at_the_texture_shift(shift):
    vertices, faces = _plane()
    view = frontal_view(vertices, FRONT, mm_per_pixel=0.5, margin_mm=0.0)
    model_image, model_seen = render_view(view, vertices, faces, _texture(vertices))
    input_image, input_seen = render_view(view, vertices, faces, _texture(vertices, shift))
    centres = np.array([[-8.0, 5.0, 0.0], [6.0, -4.0, 0.0], [0.0, 0.0, 0.0]])
    maps = patch_maps(view, model_image, model_seen, input_image, input_seen, centres,
                      patch_radius_mm=4.0, search_radius_mm=6.0)
    found = centres + np.array([*shift, 0.0])
    assert (maps.contrast > 0.5).all()
    # d_UV is lowest at the shifted point, and 0.5 (no information) outside the window.
    np.testing.assert_allclose(maps.d_uv(np.arange(3), found), 0.0, atol=0.02)
    assert (maps.d_uv(np.arange(3), found + [1.5, 0.0, 0.0]) > 0.05).all()
    np.testing.assert_allclose(maps.d_uv(np.arange(3), centres + [20.0, 0.0, 0.0]), 0.5)
    s = maps.ncc.shape[1] // 2
    peaks = np.array([np.unravel_index(np.nanargmax(m), m.shape) for m in maps.ncc])[:, ::-1] - s
    peaks_mm = peaks * view.mm_per_pixel * [1.0, -1.0]     # pixel rows go down, mm up
    np.testing.assert_allclose(peaks_mm, np.tile(shift, (3, 1)), atol=0.5)


def test_flat_templates_say_nothing():
    vertices, faces = _plane()
    view = frontal_view(vertices, FRONT, mm_per_pixel=0.5, margin_mm=0.0)
    flat = np.full((len(vertices), 3), 0.3)
    model_image, model_seen = render_view(view, vertices, faces, flat)
    input_image, input_seen = render_view(view, vertices, faces, _texture(vertices))
    maps = patch_maps(view, model_image, model_seen, input_image, input_seen, np.zeros((1, 3)))
    assert maps.contrast[0] == 0.0 and np.isnan(maps.ncc[0]).all()
    np.testing.assert_allclose(maps.d_uv(np.zeros(5, dtype=int), np.random.default_rng(0).normal(size=(5, 3))), 0.5)
