"""Widened synthetic scans: each framing holds what it claims, untextured copies, wide poses."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.datasets.synth import WIDE, ict_surface_points, open_dataset, synthesize_dataset
from facereg.errors import DatasetError

pytestmark = pytest.mark.shared_data
SIZE = dict(width=100, height=120)
# subject s00's expressions 0..3 get face, head, shoulders, profile; s01's are shifted by one
EXPRESSIONS = ("neutral", "joy", "sadness", "surprise")


@pytest.fixture(scope="module")
def wide(tmp_path_factory, ict_archive):
    root = tmp_path_factory.mktemp("wide") / "db"
    synthesize_dataset(root, subjects=2, seed=4, expressions=EXPRESSIONS, workers=1, progress=False,
                       preview=False, **{**WIDE, "untextured_share": 0.5}, **SIZE)
    return open_dataset(root)


@pytest.fixture(scope="module")
def model(ict_archive):
    from facereg.models.ict import load_ict

    return load_ict(ict_archive)


def _summary(dataset, subject, expression):
    return next(s for s in dataset.manifest["scans"] if s["subject"] == subject and s["expression"] == expression)


def _model_frame(dataset, subject, expression):
    """Scan vertices and true landmarks in the model frame (y up, z forward, mm)."""
    gt = dataset.ground_truth(subject, expression)
    inverse = np.linalg.inv(gt["pose"])
    points = dataset.mesh(subject, expression).vertices @ inverse[:3, :3].T + inverse[:3, 3]
    landmarks = dataset.landmarks(subject, expression).positions @ inverse[:3, :3].T + inverse[:3, 3]
    return points, landmarks, gt


def test_framings_cycle_over_the_scans_and_are_recorded(wide):
    framings = {(s["subject"], s["expression"]): s["framing"] for s in wide.manifest["scans"]}
    assert [framings["s00", e] for e in EXPRESSIONS] == ["face", "head", "shoulders", "profile"]
    assert [framings["s01", e] for e in EXPRESSIONS] == ["head", "shoulders", "profile", "face"]
    assert set(wide.manifest["framings"]) == {"face", "head", "shoulders", "profile"}
    assert wide.manifest["parameters"]["yaw_deg"] == 35.0 and wide.manifest["parameters"]["roll_deg"] == 17.5


def test_head_framing_holds_scalp_hair_and_neck_the_face_framing_does_not(wide):
    face, face_lm, face_gt = _model_frame(wide, "s00", "neutral")
    head, head_lm, head_gt = _model_frame(wide, "s00", "joy")
    for points, lm, gt, framing in ((face, face_lm, face_gt, "face"), (head, head_lm, head_gt, "head")):
        above_brows = (points[:, 1] - lm[[19, 24], 1].mean()).max()
        behind_nose = (lm[30, 2] - points[:, 2]).max()
        parts = set(np.unique(gt["vertex_part"]).tolist())
        if framing == "face":
            assert above_brows < 70 and behind_nose < 175 and not parts & {2, 9, 10}
        else:   # hair 40-65 mm above the brows plus 4-14 mm (the crown may leave the image); ears, neck behind
            assert above_brows > 75 and behind_nose > 185 and {2, 9} <= parts and 10 not in parts


def test_shoulders_framing_is_wider_than_300_mm_with_a_torso_and_spikes(wide):
    points, _, gt = _model_frame(wide, "s00", "sadness")
    assert np.ptp(points[:, 0]) > 300
    assert (gt["vertex_part"] == 10).sum() > 0.2 * len(points)
    assert (gt["vertex_noise_mm"] >= 5.0).sum() > 10          # silhouette spikes along the ray


def test_profile_yaw_is_in_range(wide):
    for subject, expression in (("s00", "surprise"), ("s01", "sadness")):
        assert 45.0 <= abs(_summary(wide, subject, expression)["pose"]["yaw_deg"]) <= 70.0
    others = [s["pose"]["yaw_deg"] for s in wide.manifest["scans"] if s["framing"] != "profile"]
    assert max(abs(y) for y in others) <= 35.0


def test_untextured_copies_have_no_uvs_and_only_the_obj(wide):
    kinds = {s["textured"] for s in wide.manifest["scans"]}
    assert kinds == {True, False}
    for scan in wide.manifest["scans"]:
        mesh = wide.mesh(scan["subject"], scan["expression"])
        assert (mesh.uv is not None and mesh.has_texture) == scan["textured"]
        assert any(f.endswith(".png") for f in scan["files"]) == scan["textured"]
        for name in scan["files"]:
            assert (wide.root / name).is_file()


def test_visible_landmarks_lie_on_the_scan_surface_in_every_framing(wide):
    for subject, expression in wide.scans():
        mesh = wide.mesh(subject, expression)
        truth = wide.landmarks(subject, expression)
        visible = np.asarray(truth.extras["visible"], bool)
        assert visible.sum() >= 20
        # depth noise 0.1 mm and the 0.5 mm visibility gap
        assert mesh.closest_points(truth.positions[visible]).distance_mm.max() < 0.7


def test_ground_truth_is_exact_on_ict_hits_and_nan_on_proxies(wide, model):
    mesh = wide.mesh("s00", "sadness")
    gt = wide.ground_truth("s00", "sadness")
    surface = ict_surface_points(gt, model.faces)
    proxy = gt["vertex_face"] < 0
    assert set(np.unique(gt["vertex_part"][proxy]).tolist()) == {9, 10}
    assert np.isnan(surface[proxy]).all()
    ray = mesh.vertices[~proxy] / np.linalg.norm(mesh.vertices[~proxy], axis=1, keepdims=True)
    rebuilt = surface[~proxy] + ray * gt["vertex_noise_mm"][~proxy, None]
    assert np.abs(rebuilt - mesh.vertices[~proxy]).max() < 1e-3


def test_same_seed_same_bytes_with_framings(tmp_path, ict_archive):
    roots = [tmp_path / "a", tmp_path / "b"]
    for root in roots:
        synthesize_dataset(root, subjects=1, seed=9, expressions=("neutral", "joy"), workers=1, progress=False,
                           preview=False, framings=("shoulders", "profile"), untextured_share=0.5, **SIZE)
    files = sorted(p.relative_to(roots[0]) for p in roots[0].rglob("*") if p.is_file())
    assert len(files) >= 7
    for name in files:
        assert (roots[0] / name).read_bytes() == (roots[1] / name).read_bytes(), name


def test_unknown_framing_is_a_one_line_error(tmp_path, ict_archive):
    with pytest.raises(DatasetError, match=r"unknown framings \['torso'\]; use some of face, head, shoulders, profile"):
        synthesize_dataset(tmp_path / "x", subjects=1, framings=("face", "torso"), workers=1, progress=False)
    with pytest.raises(DatasetError, match="untextured share must be between 0 and 1, got 2"):
        synthesize_dataset(tmp_path / "x", subjects=1, untextured_share=2, workers=1, progress=False)
