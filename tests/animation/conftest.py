"""Synthetic registered faces for the animation tests (analytic truth, no data files needed)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation


@pytest.fixture(scope="session")
def sphere():
    """A face-sized icosphere (642 vertices, radius 80 mm): vertices, faces."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=80.0)
    return np.array(mesh.vertices), np.array(mesh.faces, dtype=np.int64)


def compact_bump(vertices, centre, radius_mm, offset_mm):
    """(n, 3) displacement: cos^2 fall-off to exactly zero beyond `radius_mm` from `centre`."""
    distance = np.linalg.norm(vertices - np.asarray(centre), axis=1)
    profile = np.where(distance < radius_mm, np.cos(0.5 * np.pi * distance / radius_mm) ** 2, 0.0)
    return profile[:, None] * np.asarray(offset_mm, dtype=np.float64)


def random_pose(rng, *, angle_rad=0.2, shift_mm=15.0):
    """(4, 4) rigid transform with a random axis, the given angle and a random shift."""
    rng = np.random.default_rng(rng)
    axis = rng.normal(size=3)
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle_rad).as_matrix()
    matrix[:3, 3] = rng.uniform(-shift_mm, shift_mm, 3)
    return matrix


def write_registered(root: Path, faces, people: dict[str, dict[str, np.ndarray]], *,
                     statuses: dict[tuple[str, str], np.ndarray] | None = None,
                     textured: bool = False) -> Path:
    """A registered-dataset folder as `register_dataset` writes it.

    manifest.json, topology.npz (a trivial Topology over `faces`), <person>/<expr>.npy, and a
    <expr>.reg.npz sidecar per scan with its status flags (all PROJECTED unless `statuses` gives
    them); with `textured`, also <expr>.obj with per-vertex UVs and a small texture.
    """
    from facereg.io import save_mesh
    from facereg.mesh import FaceMesh
    from facereg.registration import PROJECTED
    from facereg.registration.dataset import EXPRESSIONS, FORMAT_NAME, FORMAT_VERSION

    faces = np.asarray(faces, dtype=np.int64)
    n, m = int(faces.max()) + 1, len(faces)
    root.mkdir(parents=True, exist_ok=True)
    np.savez(root / "topology.npz", faces=faces, face_parent=np.arange(m), vertex_parent_face=np.zeros(n, np.int64),
             vertex_barycentric=np.full((n, 3), 1 / 3), base_count=np.int64(0),
             vertex_edge=np.full((n, 2), -1, np.int64), level_vertex_count=np.array([n]), levels=np.int64(0),
             base_name=np.str_("test"))
    scans = []
    for person, expressions in people.items():
        (root / person).mkdir(exist_ok=True)
        for name, vertices in expressions.items():
            vertices = np.asarray(vertices, dtype=np.float64)
            np.save(root / person / f"{name}.npy", vertices)
            status = (statuses or {}).get((person, name), np.full(n, PROJECTED, np.uint8))
            np.savez(root / person / f"{name}.reg.npz", status=np.asarray(status, np.uint8))
            if textured:
                uv = (vertices[:, :2] - vertices[:, :2].min(0)) / np.ptp(vertices[:, :2], axis=0).max()
                texture = np.zeros((16, 16, 3), np.uint8)
                texture[..., 0] = np.arange(16)[:, None] * 16
                texture[..., 1] = 180
                save_mesh(root / person / f"{name}.obj",
                          FaceMesh(vertices, faces, uv=uv, face_uv=faces, texture=texture))
            scans.append({"subject": person, "expression": name})
    order = lambda e: (EXPRESSIONS.index(e), e) if e in EXPRESSIONS else (len(EXPRESSIONS), e)
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "base": "test", "levels": 0,
                "vertex_count": n, "face_count": m, "subjects": sorted(people),
                "expressions": sorted({e for x in people.values() for e in x}, key=order), "scans": scans}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


@pytest.fixture
def helpers():
    class Helpers:
        bump = staticmethod(compact_bump)
        pose = staticmethod(random_pose)
        registered = staticmethod(write_registered)
    return Helpers
