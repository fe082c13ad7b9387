"""Synthetic scan database: ground truth is exact, expressions differ, output is deterministic."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.datasets.expressions import EXPRESSIONS, RECIPES, expression_shape_weights
from facereg.datasets.synth import (SynthDataset, ict_surface_points, open_dataset, synthesize_dataset)
from facereg.errors import DatasetError

NOISE = 0.1
SIZE = dict(width=100, height=120)
pytestmark = pytest.mark.shared_data


@pytest.fixture(scope="session")
def model(ict_archive):
    from facereg.models.ict import load_ict

    return load_ict(ict_archive)


@pytest.fixture(scope="session")
def dataset(tmp_path_factory, model) -> SynthDataset:
    root = tmp_path_factory.mktemp("synth") / "db"
    synthesize_dataset(root, subjects=2, seed=7, noise_mm=NOISE, holes=2.0, workers=1, progress=False, **SIZE)
    return open_dataset(root)


def _model_frame(gt, points):
    inverse = np.linalg.inv(gt["pose"])
    return points @ inverse[:3, :3].T + inverse[:3, 3]


def test_manifest_lists_every_scan_and_file(dataset):
    manifest = dataset.manifest
    assert dataset.subjects == ("s00", "s01")
    assert dataset.expressions == EXPRESSIONS
    assert manifest["seed"] == 7 and manifest["parameters"]["width"] == 100
    assert manifest["generator_version"] >= 1
    assert len(manifest["scans"]) == 14
    assert {r["expression"] for r in manifest["expression_recipes"]} == set(EXPRESSIONS) - {"neutral"}
    for name in manifest["files"]:
        assert (dataset.root / name).is_file(), name
    assert "preview.png" in manifest["files"]


def test_scan_is_a_textured_range_mesh_in_the_camera_frame(dataset, model):
    mesh = dataset.mesh("s00", "neutral")
    gt = dataset.ground_truth("s00", "neutral")
    assert mesh.has_texture and mesh.texture.shape[:2] == (240, 200)
    assert 3000 < mesh.vertex_count < 12000
    assert np.all(mesh.vertices[:, 2] < -400)                 # in front of the camera (looking down -z)
    assert gt["vertex_face"].shape == (mesh.vertex_count,)
    assert gt["ict_vertices"].shape == (model.vertex_count, 3)
    assert np.allclose(np.linalg.det(gt["pose"][:3, :3]), 1.0)
    assert mesh.uv.min() >= 0 and mesh.uv.max() <= 1


def test_visible_landmarks_lie_on_the_scan(dataset):
    for subject, expression in dataset.scans():
        mesh = dataset.mesh(subject, expression)
        landmarks = dataset.landmarks(subject, expression)
        visible = landmarks.extras["visible"].astype(bool)
        assert landmarks.scheme == "ibug68" and visible.sum() >= 40, (subject, expression)
        distance = mesh.closest_points(landmarks.positions[visible]).distance_mm
        assert distance.max() < 0.5 + 4 * NOISE, (subject, expression, distance.max())
        assert len(landmarks.to_scheme("facereg48")) == 48


def test_invisible_landmarks_are_hidden_or_off_the_scan(dataset):
    landmarks = dataset.landmarks("s00", "neutral")
    sight = landmarks.extras["line_of_sight"].astype(bool)
    assert not np.any(landmarks.extras["visible"].astype(bool) & ~sight)
    assert np.all(landmarks.vertex_index[~landmarks.extras["visible"].astype(bool)] == -1)


def test_vertex_correspondence_maps_onto_the_ict_instance(dataset, model):
    for subject, expression in [("s00", "neutral"), ("s01", "surprise"), ("s01", "disgust")]:
        mesh = dataset.mesh(subject, expression)
        gt = dataset.ground_truth(subject, expression)
        surface = ict_surface_points(gt, model.faces)
        offset = np.linalg.norm(mesh.vertices - surface, axis=1)
        assert offset.max() < 4 * NOISE + 1e-5
        assert np.allclose(offset, np.abs(gt["vertex_noise_mm"]), atol=1e-5)   # OBJ keeps 6 decimals
        assert np.all(gt["vertex_barycentric"] > -1e-6) and np.allclose(gt["vertex_barycentric"].sum(1), 1)


def test_expressions_differ_where_they_should(dataset, model):
    lm = model.landmark_vertices()
    for subject in dataset.subjects:
        frames = {}
        for expression in ("neutral", "joy", "surprise"):
            gt = dataset.ground_truth(subject, expression)
            frames[expression] = _model_frame(gt, gt["ict_vertices"][lm])
        chin = {e: p[8, 1] - p[30, 1] for e, p in frames.items()}            # chin below the nose tip
        corners = {e: p[[48, 54], 1].mean() - p[30, 1] for e, p in frames.items()}
        assert chin["surprise"] < chin["neutral"] - 5.0                      # jaw open
        assert corners["joy"] > corners["neutral"] + 2.0                     # lip corners raised


def test_same_seed_same_bytes(dataset, tmp_path):
    again = tmp_path / "again"
    synthesize_dataset(again, subjects=1, seed=7, noise_mm=NOISE, holes=2.0, expressions=("neutral", "surprise"),
                       workers=2, progress=False, preview=False, **SIZE)
    for expression in ("neutral", "surprise"):
        for suffix in (".obj", ".png", ".landmarks.json", ".gt.npz"):
            name = f"s00/{expression}{suffix}"
            assert (again / name).read_bytes() == (dataset.root / name).read_bytes(), name
    other = tmp_path / "other"
    synthesize_dataset(other, subjects=1, seed=8, expressions=("neutral",), workers=1, progress=False,
                       preview=False, **SIZE)
    assert (other / "s00/neutral.obj").read_bytes() != (dataset.root / "s00/neutral.obj").read_bytes()


def test_recipes_follow_emfacs():
    assert set(RECIPES["surprise"]) == {"AU1", "AU2", "AU5", "AU26"}
    weights = expression_shape_weights("joy", rng=0, variation=0.0)
    assert weights == {"cheekSquint_L": 0.7, "cheekSquint_R": 0.7, "mouthSmile_L": 0.85, "mouthSmile_R": 0.85}
    assert expression_shape_weights("neutral", rng=0) == {}
    with pytest.raises(ValueError):
        expression_shape_weights("boredom")


def test_user_mistakes_raise_dataset_error(tmp_path, dataset):
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("mine")
    with pytest.raises(DatasetError):
        synthesize_dataset(tmp_path / "busy", subjects=1, workers=1, progress=False, **SIZE)
    with pytest.raises(DatasetError):
        synthesize_dataset(tmp_path / "new", subjects=0, progress=False)
    with pytest.raises(DatasetError):
        synthesize_dataset(tmp_path / "new", expressions=("boredom",), progress=False)
    with pytest.raises(DatasetError):
        open_dataset(tmp_path / "busy")
    with pytest.raises(DatasetError):
        dataset.scan_path("s99", "joy")
