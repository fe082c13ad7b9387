"""Candidate detection: Shi-Tomasi through the UV lookup, rendering, curvature, grid, spacing."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facereg.landmarks import candidates as cand
from facereg.mesh import FaceMesh

SQUARE_MM = 10.0


def _plane(size_mm: float, spacing_mm: float):
    xs = np.arange(0.0, size_mm + 1e-9, spacing_mm)
    x, y = np.meshgrid(xs, xs)
    vertices = np.stack([x, y, np.zeros_like(x)], axis=-1).reshape(-1, 3)
    n = len(xs)
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    return vertices, faces


def _checker(x_mm, y_mm):
    return ((np.floor(x_mm / SQUARE_MM) + np.floor(y_mm / SQUARE_MM)) % 2).astype(bool)


def _inner_corners(size_mm, margin_mm):
    ticks = np.arange(SQUARE_MM, size_mm - 1e-9, SQUARE_MM)
    gx, gy = np.meshgrid(ticks, ticks)
    corners = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    inside = np.all((corners[:, :2] >= margin_mm) & (corners[:, :2] <= size_mm - margin_mm), axis=1)
    return corners, inside


def _checker_plane_mesh(size_mm=100.0, pixels=1000):
    """Plane [0, size]^2 mm, UV = position / size, texture a checkerboard of 10 mm squares."""
    vertices, faces = _plane(size_mm, 2.0)
    uv = vertices[:, :2] / size_mm
    col, row = np.meshgrid(np.arange(pixels), np.arange(pixels))
    # Pixel (col, row) is at u = col / (w - 1), v = 1 - row / (h - 1) (geometry.sample_texture).
    x_mm, y_mm = col / (pixels - 1) * size_mm, (1 - row / (pixels - 1)) * size_mm
    texture = np.where(_checker(x_mm, y_mm)[..., None], 230, 25).astype(np.uint8).repeat(3, axis=2)
    return FaceMesh(vertices, faces, uv=uv, face_uv=faces, texture=texture)


def test_uv_lookup_covers_the_triangles_and_inverts_the_uvs():
    mesh = _checker_plane_mesh(pixels=300)
    lookup = cand.uv_lookup(mesh)
    assert (lookup.face_index >= 0).all()             # the plane covers the whole texture
    rows, cols = np.mgrid[0:300:37, 0:300:41]
    face = lookup.face_index[rows, cols].ravel()
    bary = lookup.barycentric[rows, cols].reshape(-1, 3).astype(np.float64)
    points = mesh.barycentric_to_points(face, bary)
    expected_x = cols.ravel() / 299 * 100.0
    expected_y = (1 - rows.ravel() / 299) * 100.0
    assert np.allclose(points[:, 0], expected_x, atol=1e-3) and np.allclose(points[:, 1], expected_y, atol=1e-3)


def test_rasterize_leaves_uncovered_pixels_empty_and_uses_depth():
    tri = np.array([[[1.0, 1.0], [8.0, 1.0], [1.0, 8.0]], [[1.0, 1.0], [8.0, 1.0], [1.0, 8.0]]])
    lookup = cand.rasterize_triangles(tri, (10, 10), depth=np.array([[5.0] * 3, [1.0] * 3]))
    assert lookup.face_index[9, 9] == -1 and lookup.face_index[0, 0] == -1
    assert lookup.face_index[2, 2] == 1               # the nearer of two coincident triangles
    assert np.count_nonzero(lookup.face_index >= 0) == 36   # lattice points of the triangle


def test_checkerboard_corners_land_on_checker_corners():
    mesh = _checker_plane_mesh()
    result = cand.detect_candidates(mesh, extra_detectors=())
    corners, inside = _inner_corners(100.0, margin_mm=5.0)
    assert set(result.source.tolist()) == {"texture"}
    distance, _ = cKDTree(corners).query(result.points)
    assert distance.max() < 1.0                       # every candidate is a checker corner
    found, _ = cKDTree(result.points).query(corners[inside])
    assert found.max() < 1.0                          # and every inner corner is found
    # Candidate fields agree with each other.
    assert np.allclose(mesh.barycentric_to_points(result.face_index, result.barycentric), result.points)
    assert np.all(np.any(mesh.faces[result.face_index] == result.vertex_index[:, None], axis=1))


def _seamed_checker_mesh(size_mm=100.0, pixels=800):
    """The checker plane cut at x = 50 mm into two UV charts; the right chart mirrored in u."""
    vertices, faces = _plane(size_mm, 2.0)
    centroid_x = vertices[faces, 0].mean(axis=1)
    right = centroid_x > size_mm / 2
    # Per-corner UVs: seam vertices get one UV in each chart.
    corner_xy = vertices[faces][:, :, :2]
    u_left = corner_xy[..., 0] / size_mm * 0.9                   # x in [0, 50] -> u in [0, 0.45]
    u_right = 1.0 - (corner_xy[..., 0] - size_mm / 2) / size_mm * 0.9   # mirrored: u in [0.55, 1]
    u = np.where(right[:, None], u_right, u_left)
    v = corner_xy[..., 1] / size_mm
    uv = np.stack([u, v], axis=-1).reshape(-1, 2)
    face_uv = np.arange(len(uv)).reshape(-1, 3)
    height, width = pixels, 2 * pixels
    col, row = np.meshgrid(np.arange(width), np.arange(height))
    u_px, v_px = col / (width - 1), 1 - row / (height - 1)
    x_mm = np.where(u_px <= 0.45, u_px / 0.9 * size_mm, size_mm / 2 + (1 - u_px) / 0.9 * size_mm)
    y_mm = v_px * size_mm
    chart = (u_px <= 0.45) | (u_px >= 0.55)
    texture = np.where(_checker(x_mm, y_mm), 230, 25).astype(np.uint8)
    texture[~chart] = 0                                          # atlas background
    return FaceMesh(vertices, faces, uv=uv, face_uv=face_uv, texture=np.repeat(texture[..., None], 3, 2))


def test_seams_map_both_charts_back_to_the_surface():
    mesh = _seamed_checker_mesh()
    result = cand.detect_candidates(mesh, extra_detectors=())
    corners, inside = _inner_corners(100.0, margin_mm=5.0)
    distance, _ = cKDTree(corners).query(result.points)
    assert len(result.points) > 0 and distance.max() < 1.0      # no candidate from chart borders
    off_seam = inside & (np.abs(corners[:, 0] - 50.0) > 5.0)
    found, _ = cKDTree(result.points).query(corners[off_seam])
    assert found.max() < 1.0
    assert (result.points[:, 0] > 55).sum() >= 12 and (result.points[:, 0] < 45).sum() >= 12


def _bumpy_surface():
    """An uncoloured 80 x 80 mm sheet with a 6 mm Gaussian bump (a nose-tip stand-in)."""
    vertices, faces = _plane(80.0, 1.0)
    r2 = (vertices[:, 0] - 40) ** 2 + (vertices[:, 1] - 40) ** 2
    vertices[:, 2] = 12.0 * np.exp(-r2 / (2 * 8.0 ** 2))
    return FaceMesh(vertices, faces)


def test_no_colour_gives_curvature_and_grid_only_with_spacing_and_cap():
    mesh = _bumpy_surface()
    # Fits are made at centres radius/4 apart, so extrema are placed to ~radius/4: use 8 mm here.
    result = cand.detect_candidates(mesh, min_distance_mm=3.0, max_candidates=400, curvature_radius_mm=8.0)
    assert set(result.source.tolist()) <= {"curvature", "grid"} and "curvature" in result.source
    assert len(result.points) == 400
    pairs = cKDTree(result.points).query_pairs(3.0 - 1e-9)
    assert not pairs
    tip = np.array([40.0, 40.0, 12.0])
    curvature_points = result.points[result.source == "curvature"]
    assert np.linalg.norm(curvature_points - tip, axis=1).min() < 2.0
    # The capped grid still spans the sheet (coarse-to-fine order), not one corner of it.
    assert np.ptp(result.points[:, 0]) > 70 and np.ptp(result.points[:, 1]) > 70


def test_grid_alone_covers_the_surface():
    mesh = _bumpy_surface()
    result = cand.detect_candidates(mesh, min_distance_mm=4.0, extra_detectors=("grid",))
    gap, _ = cKDTree(result.points).query(mesh.vertices)
    assert gap.max() < 4.0 + 1e-6      # a maximal spacing set: everything within the spacing
    assert len(result.points) < 0.2 * mesh.vertex_count


def test_false_colour_and_vertex_mask():
    mesh = _bumpy_surface()
    colours = np.where(_checker(mesh.vertices[:, 0], mesh.vertices[:, 1])[:, None], 255, 0).repeat(3, 1)
    false = FaceMesh(mesh.vertices, mesh.faces, vertex_colors=colours, colors_are_false=True)
    result = cand.detect_candidates(false)
    assert "render" not in result.source
    mask = mesh.vertices[:, 0] < 40
    masked = cand.detect_candidates(mesh, vertex_mask=mask)
    assert masked.points[:, 0].max() < 41.0


def test_vertex_coloured_mesh_uses_the_frontal_rendering():
    vertices, faces = _plane(60.0, 0.5)
    colours = np.where(_checker(vertices[:, 0], vertices[:, 1])[:, None], 230, 25).repeat(3, 1)
    mesh = FaceMesh(vertices, faces, vertex_colors=colours.astype(np.uint8))
    result = cand.detect_candidates(mesh, extra_detectors=())
    assert set(result.source.tolist()) == {"render"}
    corners, inside = _inner_corners(60.0, margin_mm=5.0)
    distance, _ = cKDTree(corners).query(result.points)
    assert distance.max() < 1.0
    found, _ = cKDTree(result.points).query(corners[inside])
    assert found.max() < 1.0


def test_thin_by_priority_matches_the_sequential_greedy_loop():
    rng = np.random.default_rng(11)
    points = rng.uniform(0, 30, size=(400, 3))
    fast = cand.thin_by_priority(points, min_distance_mm=3.0)
    slow = np.zeros(len(points), dtype=bool)
    for i in range(len(points)):      # reference: 400 points
        kept = points[slow]
        slow[i] = len(kept) == 0 or np.linalg.norm(kept - points[i], axis=1).min() > 3.0
    assert np.array_equal(fast, slow)


@pytest.mark.shared_data
def test_james_landmarks_have_candidates_nearby(menpo_dir):
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks

    mesh = load_mesh(menpo_dir / "james.obj")
    landmarks = mesh.closest_points(read_landmarks(menpo_dir / "james.ljson").positions).points
    result = cand.detect_candidates(mesh)
    distance, _ = cKDTree(result.points).query(landmarks)
    assert len(result.points) <= 5000 and "texture" in result.source
    assert (distance <= 3.0).sum() >= 60 and (distance <= 5.0).sum() >= 66   # measured 64 and 68
