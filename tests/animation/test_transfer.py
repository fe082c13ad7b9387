"""Expression transfer: onto the source itself it reproduces the expressions; frames and affine maps."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from facereg.animation import (METHODS, DeformationTransfer, deformation_gradients, face_size_ratio,
                               transfer_displacements, transfer_expressions, write_expression_objs)
from facereg.errors import DatasetError, InputFileError
from facereg.geometry import transform_points
from facereg.io import load_mesh, save_mesh
from facereg.mesh import FaceMesh
from helpers import flat_grid


def _expressions(vertices, helpers):
    return np.stack([helpers.bump(vertices, (0, -80, 0), 50.0, (0, 4, 9)),
                     helpers.bump(vertices, (30, 40, 60), 35.0, (-3, 5, 2)),
                     helpers.bump(vertices, (0, 0, 80), 60.0, (0, 0, -7))])


@pytest.mark.parametrize("method", METHODS)
def test_transfer_onto_the_source_itself_reproduces_it(sphere, helpers, method):
    vertices, faces = sphere
    displacements = _expressions(vertices, helpers)
    out = transfer_displacements(vertices, displacements, vertices, method=method, faces=faces, smooth=False)
    assert np.abs(out - displacements).max() < 1e-9


@pytest.mark.parametrize("method", ["scaled", "deformation"])
def test_onto_a_moved_and_scaled_copy_the_motion_follows_the_copy(sphere, helpers, method):
    vertices, faces = sphere
    displacements = _expressions(vertices, helpers)
    pose = helpers.pose(4, angle_rad=0.6)
    pose[:3, :3] *= 1.25
    target = transform_points(vertices, pose)
    out = transfer_displacements(vertices, displacements, target, method=method, faces=faces, smooth=False)
    expected = np.stack([transform_points(vertices + d, pose) for d in displacements]) - target
    assert np.abs(out - expected).max() < 1e-8
    assert np.isclose(face_size_ratio(vertices, target), 1.25)


def test_plain_transfer_rotates_but_does_not_scale(sphere, helpers):
    vertices, faces = sphere
    displacements = _expressions(vertices, helpers)
    pose = helpers.pose(4, angle_rad=0.6)
    pose[:3, :3] *= 1.25
    out = transfer_displacements(vertices, displacements, transform_points(vertices, pose), method="plain")
    assert np.allclose(out, displacements @ (pose[:3, :3] / 1.25).T)


def test_deformation_transfer_reproduces_a_conformal_affine_map_on_another_shape(sphere):
    vertices, faces = sphere
    linear = 1.2 * Rotation.from_rotvec([0.1, 0.2, -0.1]).as_matrix()
    deformed = vertices @ linear.T + [3.0, 4.0, 5.0]
    target = vertices * [1.0, 1.3, 0.8]                    # an ellipsoid: another face shape
    out = transfer_displacements(vertices, deformed - vertices, target, method="deformation", faces=faces,
                                 smooth=False)[0]
    residual = target + out - target @ linear.T
    assert np.abs(residual - residual.mean(axis=0)).max() < 1e-8


def test_deformation_transfer_reproduces_any_affine_map_on_a_flat_face():
    vertices, faces = flat_grid(15, 120.0)
    linear = np.array([[1.1, 0.2, 0.0], [-0.1, 0.9, 0.0], [0.3, 0.1, 1.0]])
    target = vertices * [0.8, 1.2, 1.0] + [0.0, 0.0, 0.0]  # stretched in-plane
    gradients = deformation_gradients(vertices, vertices @ linear.T, faces)
    assert gradients.shape == (1, len(faces), 3, 3)
    solver = DeformationTransfer(target, faces)
    out = solver.solve(gradients, np.zeros((1, len(vertices), 3)))[0]
    residual = target + out - target @ linear.T
    assert np.abs(residual - residual.mean(axis=0)).max() < 1e-8


def test_deformation_solve_handles_two_components_and_a_degenerate_triangle(sphere, helpers):
    vertices, faces = sphere
    both = np.concatenate([vertices, vertices + [300.0, 0, 0]])
    both_faces = np.concatenate([faces, faces + len(vertices)])
    both_faces = np.concatenate([both_faces, [[0, 0, 1]]])   # a degenerate triangle
    displacements = np.concatenate([_expressions(vertices, helpers)] * 2, axis=1)
    out = transfer_displacements(both, displacements, both, method="deformation", faces=both_faces, smooth=False)
    assert np.abs(out - displacements).max() < 1e-9


def test_transfer_expressions_from_obj_files(sphere, helpers, tmp_path):
    vertices, faces = sphere
    displacements = _expressions(vertices, helpers)
    rng = np.random.default_rng(2)
    save_mesh(tmp_path / "a0.obj", FaceMesh(vertices, faces))
    names = ["a_joy", "a_up", "a_back"]
    for name, d in zip(names, displacements):
        save_mesh(tmp_path / f"{name}.obj", FaceMesh(transform_points(vertices + d, helpers.pose(rng)), faces))
    target = vertices * [1.05, 0.95, 1.0]
    save_mesh(tmp_path / "b0.obj", FaceMesh(target, faces))
    sources = [tmp_path / f"{n}.obj" for n in names]
    result = transfer_expressions(tmp_path / "a0.obj", sources, tmp_path / "b0.obj", method="plain", unit="mm",
                                  smooth=False)
    assert result.target_names == names
    assert np.abs(result.displacements - displacements).max() < 0.05
    written = write_expression_objs(tmp_path / "out", result)
    assert sorted(p.name for p in written if p.suffix == ".obj") == sorted(f"{n}.obj" for n in names)
    back = load_mesh(tmp_path / "out" / "a_joy.obj", unit="mm")
    assert np.abs(back.vertices - result.target("a_joy")).max() < 1e-4
    gltf = pytest.importorskip("facereg.export.gltf")
    info = gltf.write_glb(tmp_path / "t.glb", **result.glb_arguments())
    assert info.target_names == names
    deformation = transfer_expressions(tmp_path / "a0.obj", sources, tmp_path / "b0.obj", method="deformation",
                                       unit="mm")
    assert np.abs(deformation.displacements - displacements).max() < 1.0


def test_transfer_errors(sphere, tmp_path):
    vertices, faces = sphere
    save_mesh(tmp_path / "a0.obj", FaceMesh(vertices, faces))
    small = trimesh.creation.icosphere(subdivisions=2, radius=80.0)
    save_mesh(tmp_path / "small.obj", FaceMesh(small.vertices, small.faces))
    with pytest.raises(DatasetError, match="same registered topology"):
        transfer_expressions(tmp_path / "a0.obj", [tmp_path / "small.obj"], tmp_path / "a0.obj", unit="mm")
    with pytest.raises(InputFileError, match="file not found"):
        transfer_expressions(tmp_path / "a0.obj", [tmp_path / "none.obj"], tmp_path / "a0.obj", unit="mm")
    with pytest.raises(InputFileError, match="no source"):
        transfer_expressions(tmp_path / "a0.obj", [], tmp_path / "a0.obj")
