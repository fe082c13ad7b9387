"""Caricature: factor 0 gives the mean face, 1 the person; the mean of rigid copies is the shape."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.animation import caricature, exaggerate, mean_face, mean_onto
from facereg.errors import DatasetError
from facereg.geometry import transform_points


def _people(vertices, helpers, count=4, seed=5):
    rng = np.random.default_rng(seed)
    shapes = [vertices * rng.uniform(0.9, 1.1, 3) + helpers.bump(vertices, rng.normal(size=3) * 50, 40.0,
                                                                  rng.normal(0, 4, 3)) for _ in range(count)]
    return shapes, [transform_points(s, helpers.pose(rng)) for s in shapes]


def test_mean_of_rigidly_moved_copies_is_the_shape(sphere, helpers):
    vertices, _ = sphere
    rng = np.random.default_rng(1)
    copies = np.stack([transform_points(vertices, helpers.pose(rng)) for _ in range(4)])
    mean = mean_face(copies).mean
    assert np.abs(mean_onto(vertices, mean) - vertices).max() < 1e-9


def test_factor_zero_is_the_mean_and_one_the_person(sphere, helpers):
    vertices, _ = sphere
    _, posed = _people(vertices, helpers)
    mean = mean_face(np.stack(posed)).mean
    person = posed[2]
    mean_here = mean_onto(person, mean)
    assert np.abs(exaggerate(person, mean_here, 0.0) - mean_here).max() < 1e-12
    assert np.abs(exaggerate(person, mean_here, 1.0) - person).max() < 1e-12
    double = exaggerate(person, mean_here, 2.0)
    assert np.allclose(double - person, person - mean_here)
    # mean_here is the mean itself, only moved: same shape up to a rigid motion.
    distances = lambda v: np.linalg.norm(v[:50, None] - v[None, :50], axis=2)
    assert np.allclose(distances(mean_here), distances(mean), atol=1e-9)


def test_the_mean_does_not_depend_on_head_poses(sphere, helpers):
    vertices, _ = sphere
    shapes, posed = _people(vertices, helpers)
    a = mean_face(np.stack(shapes)).mean
    b = mean_face(np.stack(posed)).mean
    assert np.abs(mean_onto(a, b) - a).max() < 1e-6


def test_caricature_of_a_registered_dataset(sphere, helpers, tmp_path):
    vertices, faces = sphere
    _, posed = _people(vertices, helpers)
    root = helpers.registered(tmp_path / "reg", faces, {f"s{i:02d}": {"neutral": v} for i, v in enumerate(posed)})
    result = caricature(root, "s01", factor=1.5, smooth=False)
    assert result.people == ["s00", "s01", "s02", "s03"]
    animation = result.animation
    assert animation.target_names == ["caricature"]
    assert np.array_equal(animation.frames()[0], result.mean)
    assert np.allclose(animation.frames()[-1], result.vertices)
    assert np.allclose(result.vertices, result.mean + 1.5 * (posed[1] - result.mean))
    gltf = pytest.importorskip("facereg.export.gltf")
    info = gltf.write_glb(tmp_path / "c.glb", **animation.glb_arguments())
    assert info.target_names == ["caricature"]


def test_a_mean_needs_two_people(sphere, helpers, tmp_path):
    vertices, faces = sphere
    root = helpers.registered(tmp_path / "reg", faces, {"s00": {"neutral": vertices}})
    with pytest.raises(DatasetError, match="at least 2"):
        caricature(root, "s00")


def test_unreliable_vertices_are_filled_not_exaggerated():
    import trimesh

    from facereg.animation import exaggerate

    sphere = trimesh.creation.icosphere(subdivisions=3, radius=80.0)
    mean = np.asarray(sphere.vertices)
    person = mean * 1.05                            # a smooth, uniform difference
    broken = person.copy()
    reliable = mean[:, 2] < 60.0                    # the cap above z = 60 was not scanned ...
    broken[~reliable] += [0.0, 0.0, 40.0]           # ... and holds garbage
    truth = exaggerate(person, mean, 2.0)
    filled = exaggerate(broken, mean, 2.0, faces=sphere.faces, reliable=reliable, smooth=False)
    assert np.abs(exaggerate(broken, mean, 2.0) - truth)[~reliable].max() > 70.0
    assert np.linalg.norm(filled - truth, axis=1)[~reliable].max() < 4.0
    assert np.allclose(filled[reliable], truth[reliable])
