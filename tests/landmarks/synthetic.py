"""Synthetic textured ICT faces with known landmarks, for the matcher's tests and the benchmark.

Stand-in for the synthetic scan database: the ICT instance's face part (no scanner simulation),
painted with a procedural albedo, posed by a similarity transform. The landmarks are the ICT
landmark vertices of the same instance, so model and input landmarks mean the same points.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.spatial.transform import Rotation

from facereg.io.landmarks import Landmarks
from facereg.mesh import FaceMesh
from facereg.schemes import IBUG68_NAMES


@lru_cache(maxsize=1)
def ict():
    """The ICT-FaceKit model; the calling test is skipped (the reason says how to get it) without it."""
    import pytest

    from facereg.models.ict import load_ict
    from facereg.paths import find_data, missing_data_hint

    if find_data("ict") is None:
        pytest.skip(missing_data_hint("ict"))
    return load_ict()


@lru_cache(maxsize=8)
def _albedo(person: int):
    from facereg.datasets.albedo import paint_albedo

    return paint_albedo(ict(), rng=1000 + person, size=512)


def pose_matrix(yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0, translation=(0.0, 0.0, 0.0), scale=1.0):
    matrix = np.eye(4)
    matrix[:3, :3] = scale * Rotation.from_euler("yxz", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_matrix()
    matrix[:3, 3] = translation
    return matrix


def ict_face(person: int, expression: str = "neutral", *, pose=None, identity_scale: float = 1.0
             ) -> tuple[FaceMesh, Landmarks]:
    """(mesh, landmarks) of person `person` (identity seed) showing `expression`, posed by `pose`."""
    from facereg.datasets.expressions import expression_shape_weights

    model = ict()
    identity = model.random_identity_weights(rng=person, scale=identity_scale)
    weights = None if expression == "neutral" else expression_shape_weights(expression, rng=person)
    vertices = model.instance(identity, weights)
    landmark_vertices = model.landmark_vertices()
    face_mask = model.part_face_mask("face")
    faces, face_uv = model.faces[face_mask], model.face_uv[face_mask]
    kept, faces = np.unique(faces, return_inverse=True)
    faces = faces.reshape(-1, 3)
    remap = np.full(model.vertex_count, -1)
    remap[kept] = np.arange(len(kept))
    pose = np.eye(4) if pose is None else np.asarray(pose)
    posed = vertices[kept] @ pose[:3, :3].T + pose[:3, 3]
    mesh = FaceMesh(vertices=posed, faces=faces, uv=np.clip(model.uv, 0.0, 1.0), face_uv=face_uv,
                    texture=_albedo(person).face, name=f"ict-{person}-{expression}")
    positions = vertices[landmark_vertices] @ pose[:3, :3].T + pose[:3, 3]
    landmarks = Landmarks("ibug68", IBUG68_NAMES, positions, remap[landmark_vertices])
    return mesh, landmarks
