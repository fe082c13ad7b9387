"""Correspondence consistency: parts of the face a scan lacks are flagged, they never pull vertices.

A vertex on the scan must be the same facial point whether or not the scanner saw the rest of the
face: cropping the scan (a turned head, a forehead cut by the field of view) may only turn vertices
OUTSIDE, never move the ones that stay on the scan.
"""

from __future__ import annotations

import numpy as np

from facereg.mesh import FaceMesh
from facereg.registration import FALLBACK, OUTSIDE, PROJECTED, load_base, register, subdivide
from facereg.registration.evaluate import ZONES, error_table, vertex_levels, vertex_zones

from test_subdivide import layout_landmarks, on_plane, plane_mesh  # noqa: E402  (same folder)

LEVELS = 3


def cropped(mesh: FaceMesh, keep) -> FaceMesh:
    """The plane with only the faces whose centroid (x, y) passes `keep`."""
    centroid = mesh.vertices[mesh.faces].mean(axis=1)
    return FaceMesh(mesh.vertices, mesh.faces[keep(centroid[:, 0], centroid[:, 1])])


def test_landmarks_beyond_the_scan_border_are_outside_and_move_nothing():
    base = load_base("ibug68")
    landmarks = layout_landmarks(base, on_plane)
    full = register(plane_mesh(), landmarks, levels=LEVELS)
    # The subject's right face side is not scanned (x < -60 mm): jaw_00..02 are 6-12 mm beyond it.
    scan = cropped(plane_mesh(), lambda x, y: x > -60.0)
    part = register(scan, landmarks, levels=LEVELS)
    for name in ("jaw_00", "jaw_01", "jaw_02"):
        i = base.point_names.index(name)
        assert part.status[i] & OUTSIDE
        assert np.allclose(part.vertices[i], landmarks.positions[landmarks.index(name)])
    assert part.status[base.point_names.index("jaw_04")] & PROJECTED
    on = part.on_scan_mask
    assert 0.8 < on.mean() < 1.0
    # Every vertex still on the scan is exactly where it is on the full plane: nothing slid.
    assert np.abs(part.vertices[on] - full.vertices[on]).max() < 1e-6
    assert np.all(part.vertices[on, 0] >= -60.0 - 1e-9)
    assert not np.any(part.status & FALLBACK)


def test_derived_points_beyond_the_scan_are_outside_not_pulled_to_a_landmark():
    base = load_base("ibug68")
    landmarks = layout_landmarks(base, on_plane)
    full = register(plane_mesh(), landmarks, levels=LEVELS)
    positions = base.point_positions(landmarks)
    forehead = np.array([n.startswith("forehead") for n in base.point_names])
    top = positions[forehead, 1].min() - 4.0            # crop just below the forehead row
    scan = cropped(plane_mesh(), lambda x, y: y < top)
    part = register(scan, landmarks, levels=LEVELS)
    assert np.all(part.status[:base.point_count][forehead] & OUTSIDE)
    assert np.allclose(part.vertices[:base.point_count][forehead], positions[forehead])
    on = part.on_scan_mask
    assert np.abs(part.vertices[on] - full.vertices[on]).max() < 1e-6


def test_zones_levels_and_error_table():
    base = load_base("ibug68")
    topology = subdivide(base, 2)
    zones = vertex_zones(base, topology)
    assert zones.shape == (topology.vertex_count,)
    assert set(zones) == set(ZONES)
    levels = vertex_levels(topology)
    assert levels[: base.point_count].max() == 0 and levels[-1] == 2
    assert np.all(np.diff(levels) >= 0)
    assert np.bincount(levels).tolist() == np.diff(np.r_[0, topology.level_vertex_count]).tolist()
    table = error_table([np.array([1.0, 2.0, 30.0]), np.array([4.0])],
                        [np.array(["side", "lips", "side"]), np.array(["lips"])])
    assert list(table) == ["side", "lips"]                 # report order of ZONES
    assert table["side"]["mean_mm"] == 15.5 and table["side"]["over_10mm"] == 0.5
    assert table["lips"]["count"] == 2 and table["lips"]["mean_mm"] == 3.0
