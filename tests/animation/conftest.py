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


def write_registered(root: Path, faces, people: dict[str, dict[str, np.ndarray]]) -> Path:
    """A registered-dataset folder in the issue-5 layout: topology.npz, <person>/<expr>.npy, manifest."""
    root.mkdir(parents=True, exist_ok=True)
    np.savez(root / "topology.npz", faces=np.asarray(faces, dtype=np.int64))
    for person, expressions in people.items():
        (root / person).mkdir(exist_ok=True)
        for name, vertices in expressions.items():
            np.save(root / person / f"{name}.npy", np.asarray(vertices, dtype=np.float64))
    (root / "manifest.json").write_text(json.dumps({"subjects": sorted(people)}))
    return root


@pytest.fixture
def helpers():
    class Helpers:
        bump = staticmethod(compact_bump)
        pose = staticmethod(random_pose)
        registered = staticmethod(write_registered)
    return Helpers
