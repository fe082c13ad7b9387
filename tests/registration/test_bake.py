"""Texture baking: texels read through the corners' scan UVs agree with the closest-point lookup,
and registered triangles across a UV chart seam keep the closest-point lookup."""

from __future__ import annotations

import numpy as np

from facereg.io import load_mesh
from facereg.io.landmarks import read_landmarks_on
from facereg.mesh import FaceMesh
from facereg.registration import load_base, register
from facereg.registration.texture import _interpolable_faces, bake_texture, shared_uv
from test_subdivide import layout_landmarks, on_plane, plane_mesh


def _both_bakes(registration, scan, size=256):
    uv = shared_uv(registration.base, registration.topology)
    closest = bake_texture(registration.vertices, registration.faces, uv, scan, size=size)
    through_uv = bake_texture(registration.vertices, registration.faces, uv, scan, size=size,
                              scan_face=registration.scan_face, scan_barycentric=registration.scan_barycentric,
                              on_scan=registration.on_scan_mask)
    return closest, through_uv


def _register_plane(scan):
    return register(scan, layout_landmarks(load_base("ibug68"), on_plane), levels=3)


def test_on_a_plane_the_uv_bake_is_the_closest_point_bake():
    # On a plane every texel's closest scan point is the texel itself and the scan's UVs are linear:
    # the two lookups read the same texture point (up to rounding of the last byte).
    rng = np.random.default_rng(3)
    texture = np.repeat(np.repeat(rng.integers(0, 256, (16, 16, 3), dtype=np.uint8), 8, axis=0), 8, axis=1)
    plane = plane_mesh()
    scan = FaceMesh(plane.vertices, plane.faces, uv=plane.uv, face_uv=plane.faces, texture=texture)
    registration = _register_plane(scan)
    assert _interpolable_faces(registration.faces, scan, registration.scan_face, registration.on_scan_mask).all()
    closest, through_uv = _both_bakes(registration, scan)
    assert np.abs(closest.astype(int) - through_uv.astype(int)).max() <= 1


def test_triangles_across_a_uv_seam_keep_the_closest_point_lookup():
    # The plane's left half is drawn from the right half of the texture (blue) and its right half
    # from the left half (red), a seam at x = 0: reading across the seam through interpolated UVs
    # would sweep across the texture and mix the two colours.
    plane = plane_mesh()
    n = plane.vertex_count
    x, y = plane.vertices[:, 0], plane.vertices[:, 1]
    v = 0.05 + 0.9 * (y + 130.0) / 260.0
    left_chart = np.column_stack([0.55 + 0.4 * (x + 130.0) / 130.0, v])    # x in [-130, 0] -> u in [0.55, 0.95]
    right_chart = np.column_stack([0.05 + 0.4 * x / 130.0, v])             # x in [0, 130] -> u in [0.05, 0.45]
    left = plane.vertices[plane.faces].mean(axis=1)[:, 0] < 0
    face_uv = np.where(left[:, None], plane.faces, plane.faces + n)
    texture = np.zeros((64, 64, 3), dtype=np.uint8)
    texture[:, :32] = (200, 30, 30)
    texture[:, 32:] = (30, 30, 200)
    scan = FaceMesh(plane.vertices, plane.faces, uv=np.vstack([left_chart, right_chart]), face_uv=face_uv,
                    texture=texture)
    registration = _register_plane(scan)
    interpolable = _interpolable_faces(registration.faces, scan, registration.scan_face, registration.on_scan_mask)
    assert 0 < np.count_nonzero(~interpolable) < 0.2 * len(interpolable)     # the seam's triangles
    closest, through_uv = _both_bakes(registration, scan)
    assert np.array_equal(through_uv, closest)
    colours = {tuple(c) for c in through_uv.reshape(-1, 3)}
    assert colours == {(200, 30, 30), (30, 30, 200)}


def test_james_uv_bake_is_within_a_byte_or_two_of_the_closest_point_bake(menpo_dir):
    scan = load_mesh(menpo_dir / "james.obj", unit="mm")
    registration = register(scan, read_landmarks_on(menpo_dir / "james.ljson", scan), levels=4)
    closest, through_uv = _both_bakes(registration, scan, size=512)
    difference = np.abs(closest.astype(int) - through_uv.astype(int)).max(axis=2)
    # Measured: mean 0.57/255, 99th percentile 5/255, 0.24 % of texels above 8/255 at 1024 px (the
    # two lookups land within a scan texel of each other; sharp edges of the photo make the rest).
    assert difference.mean() < 1.5
    assert np.percentile(difference, 99) <= 12
    assert np.mean(difference > 8) < 0.01
