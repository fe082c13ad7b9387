"""Fixtures shared by the registration CLI tests."""

from __future__ import annotations

import pytest

from facereg.io import save_mesh
from facereg.io.landmarks import write_landmarks
from facereg.registration import load_base
from test_subdivide import layout_landmarks, on_plane, plane_mesh


@pytest.fixture()
def scan(tmp_path):
    """(mesh path, landmarks path): a textured 260 mm plane with iBUG-68 layout landmarks, in tmp/in."""
    folder = tmp_path / "in"
    folder.mkdir()
    save_mesh(folder / "plane.obj", plane_mesh())
    write_landmarks(folder / "plane.landmarks.json", layout_landmarks(load_base("ibug68"), on_plane))
    return folder / "plane.obj", folder / "plane.landmarks.json"
