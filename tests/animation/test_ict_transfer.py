"""ICT-built faces: expression deltas are additive, so plain transfer is exact by construction.

Person A = neutral + identity_A, person B = neutral + identity_B, and both make expression k by adding
the same ICT expression deltas D_k: B's true expression is B + D_k, which plain transfer gives when
the neutrals are in one frame. A random head pose per expression scan must be removed by the
alignment for the same to hold.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facereg.animation import align_expressions, evaluate_transfer, transfer_displacements

pytestmark = pytest.mark.shared_data

RECIPES = {
    "joy": {"mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "cheekSquint_L": 0.5, "cheekSquint_R": 0.5},
    "surprise": {"browInnerUp_L": 1.0, "browInnerUp_R": 1.0, "browOuterUp_L": 1.0, "browOuterUp_R": 1.0,
                 "jawOpen": 0.5, "eyeWide_L": 0.6, "eyeWide_R": 0.6},
    "anger": {"browDown_L": 1.0, "browDown_R": 1.0, "noseSneer_L": 0.6, "noseSneer_R": 0.6},
}


def _pose(rng, angle_rad=0.15, shift_mm=10.0):
    axis = rng.normal(size=3)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle_rad).as_matrix(), rng.uniform(-shift_mm, shift_mm, 3)


@pytest.fixture(scope="module")
def ict_people(ict_archive):
    ict = pytest.importorskip("facereg.models.ict")
    model = ict.load_ict(ict_archive)
    kept, faces = np.unique(model.faces[model.part_face_mask(("face", "head_neck"))], return_inverse=True)
    rng = np.random.default_rng(2024)
    people = {}
    for name in ("A", "B"):
        weights = model.random_identity_weights(rng, count=20)
        truth = {e: model.instance(weights, recipe)[kept] for e, recipe in RECIPES.items()}
        posed = {}
        for e, vertices in truth.items():
            rotation, shift = _pose(rng)
            posed[e] = vertices @ rotation.T + shift
        people[name] = dict(neutral=model.instance(weights)[kept], truth=truth, posed=posed)
    return faces.reshape(-1, 3), people


def test_plain_transfer_of_unposed_ict_expressions_is_exact(ict_people):
    faces, people = ict_people
    a, b = people["A"], people["B"]
    deltas = np.stack([a["truth"][e] for e in RECIPES]) - a["neutral"]
    truth_b = np.stack([b["truth"][e] for e in RECIPES])
    out = transfer_displacements(a["neutral"], deltas, b["neutral"], method="plain", frame="shared")
    assert np.abs(b["neutral"] + out - truth_b).max() < 1e-9
    # Estimating the frame from two different faces costs a small rotation of the displacements.
    out = transfer_displacements(a["neutral"], deltas, b["neutral"], method="plain")
    error = np.linalg.norm(b["neutral"] + out - truth_b, axis=2)
    assert error.max() < 0.2 * np.linalg.norm(deltas, axis=2).max()


def test_alignment_removes_the_head_pose_and_transfer_stays_accurate(ict_people):
    faces, people = ict_people
    a, b = people["A"], people["B"]
    aligned = align_expressions(a["neutral"], np.stack([a["posed"][e] for e in RECIPES]))
    truth_a = np.stack([a["truth"][e] for e in RECIPES])
    assert np.abs(aligned.vertices - truth_a).mean() < 0.05
    deltas = aligned.vertices - a["neutral"]
    truth_b = np.stack([b["truth"][e] for e in RECIPES])
    baseline = np.linalg.norm(b["neutral"] - truth_b, axis=2).mean()
    for method, limit in (("plain", 0.6), ("scaled", 0.6), ("deformation", 0.8)):
        out = transfer_displacements(a["neutral"], deltas, b["neutral"], method=method, faces=faces,
                                     mask=aligned.mask)
        error = np.linalg.norm(b["neutral"] + out - truth_b, axis=2).mean()
        assert error < limit < baseline, method


def test_evaluate_transfer_table(ict_people, helpers, tmp_path):
    faces, people = ict_people
    root = helpers.registered(tmp_path / "reg", faces, {
        name: {"neutral": p["neutral"], **p["posed"]} for name, p in people.items()})
    evaluation = evaluate_transfer(root, methods=("plain", "deformation"))
    assert evaluation.pairs == [("A", "B"), ("B", "A")]
    summary = evaluation.summary()
    assert summary["plain"][0] < summary["no motion"][0] / 4
    assert summary["deformation"][0] < summary["no motion"][0] / 4
    table = evaluation.markdown()
    assert "| plain |" in table and "| joy |" in table
