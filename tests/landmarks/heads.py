"""Whole-head test scans from ICT-FaceKit: face, scalp, ears and neck, posed and with holes.

What real scans show and the face-only synthetic faces of ``synthetic.py`` do not: the face is a
small part of the surface, the mean normal no longer points forward, the most forward point may be
a shoulder or the hair. Geometry only (no texture).
"""

from __future__ import annotations

import numpy as np

from facereg.io.landmarks import Landmarks
from facereg.mesh import FaceMesh
from facereg.schemes import IBUG68_NAMES

from synthetic import ict, pose_matrix


def ict_head(person: int, expression: str = "neutral", *, yaw_deg=0.0, pitch_deg=0.0, roll_deg=0.0,
             translation=(0.0, 0.0, 0.0), holes: int = 0, rng: int = 0) -> tuple[FaceMesh, Landmarks]:
    """(mesh, landmarks) of ICT person `person`'s whole head and neck (no eyeballs, no texture),
    posed, with `holes` round holes (10-25 mm) cut away from the landmarks."""
    from facereg.datasets.expressions import expression_shape_weights

    model = ict()
    identity = model.random_identity_weights(rng=person)
    weights = None if expression == "neutral" else expression_shape_weights(expression, rng=person)
    vertices = model.instance(identity, weights)
    mask = model.part_face_mask("skin")
    kept, faces = np.unique(model.faces[mask], return_inverse=True)
    faces = faces.reshape(-1, 3)
    remap = np.full(model.vertex_count, -1)
    remap[kept] = np.arange(len(kept))
    landmark_index = remap[model.landmark_vertices()]
    local = vertices[kept]
    generator = np.random.default_rng(rng)
    landmark_points = local[landmark_index]
    centres = local[faces].mean(axis=1)
    for _ in range(holes):
        far = np.min(np.linalg.norm(local[:, None] - landmark_points[None], axis=2), axis=1) > 40.0
        centre = local[generator.choice(np.flatnonzero(far))]
        radius = generator.uniform(10.0, 25.0)
        faces = faces[np.linalg.norm(centres - centre, axis=1) > radius]
        centres = local[faces].mean(axis=1)
    pose = pose_matrix(yaw_deg, pitch_deg, roll_deg, translation)
    posed = local @ pose[:3, :3].T + pose[:3, 3]
    mesh = FaceMesh(vertices=posed, faces=faces, name=f"ict-head-{person}-{expression}")
    landmarks = Landmarks("ibug68", IBUG68_NAMES, posed[landmark_index], landmark_index)
    return mesh, landmarks
