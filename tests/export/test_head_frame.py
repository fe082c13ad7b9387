"""Exports in the canonical head frame: +y up, looking +z, origin between the eyes (rigid, mm)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from facereg import geometry
from facereg.cli import app
from facereg.export import read_glb_morphs
from facereg.export.frame import head_frame, in_frame, registered_head_frame
from facereg.io import load_mesh
from facereg.io.landmarks import read_landmarks
from facereg.mpeg4.face import mpeg4_frame
from facereg.schemes import FACEREG48_IBUG

runner = CliRunner()


@pytest.fixture(scope="module")
def james(menpo_dir):
    from facereg.mpeg4.face import _ibug_positions

    mesh = load_mesh(menpo_dir / "james.obj", load_texture=False)
    return mesh, _ibug_positions(read_landmarks(menpo_dir / "james.ljson"))


def _eyes(points):
    return 0.5 * (points[36:42].mean(axis=0) + points[42:48].mean(axis=0))


def test_head_frame_is_the_mpeg4_frame_and_ignores_the_scan_pose(james):
    _, landmarks = james
    matrix = head_frame(landmarks)
    assert np.allclose(matrix, mpeg4_frame(landmarks), atol=1e-9)
    assert np.allclose(matrix[:3, :3] @ matrix[:3, :3].T, np.eye(3), atol=1e-9)    # rigid: sizes kept
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", [25, -40, 10], degrees=True).as_matrix()
    pose[:3, 3] = [30.0, -80.0, -630.0]                                             # a camera frame
    moved = geometry.transform_points(landmarks, pose)
    # the same face in any pose lands on the same head-frame coordinates
    assert np.allclose(geometry.transform_points(moved, head_frame(moved)),
                       geometry.transform_points(landmarks, matrix), atol=1e-6)
    canonical = geometry.transform_points(landmarks, matrix)
    assert np.linalg.norm(_eyes(canonical)) < 1e-9                                  # origin between the eyes
    assert canonical[42:48, 0].mean() > canonical[36:42, 0].mean() + 50            # +x the face's left
    assert canonical[27:31, 1].mean() < 0 and canonical[8, 1] < -80                # nose, chin below
    assert canonical[30, 2] > 10                                                   # nose tip toward +z


def test_a_facereg48_face_gets_nearly_the_same_frame(james):
    _, landmarks = james
    full = head_frame(landmarks)
    subset = registered_head_frame(landmarks[list(FACEREG48_IBUG)], "facereg48")
    angle = np.degrees(Rotation.from_matrix(full[:3, :3] @ subset[:3, :3].T).magnitude())
    assert angle < 3.0 and np.allclose(full[:3, 3], subset[:3, 3], atol=3.0)


def test_in_frame_moves_points_and_rotates_displacements():
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_euler("y", 90, degrees=True).as_matrix()
    matrix[:3, 3] = [0.0, 0.0, 5.0]
    moved = in_frame({"vertices": np.array([[1.0, 0, 0]]), "morph_targets": {"a": np.array([[1.0, 0, 0]])}},
                     matrix)
    assert np.allclose(moved["vertices"], [[0, 0, 4.0]]) and np.allclose(moved["morph_targets"]["a"], [[0, 0, -1]])


@pytest.mark.parametrize("frame", ["head", "scan"])
def test_mpeg4_glb_of_james_opens_centred_and_upright(menpo_dir, james, tmp_path, frame):
    mesh, landmarks = james
    out = tmp_path / "joy.glb"
    result = runner.invoke(app, ["mpeg4", "expression", "joy", "--duration", "0.4", "--face",
                                 str(menpo_dir / "james.obj"), "--landmarks", str(menpo_dir / "james.ljson"),
                                 "-o", str(out), "--frame", frame])
    assert result.exit_code == 0, result.output
    back = read_glb_morphs(out)
    expected = mesh.vertices if frame == "scan" else geometry.transform_points(mesh.vertices, head_frame(landmarks))
    # every written vertex is an input vertex moved rigidly (seams split vertices: compare as sets)
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(expected).query(back.vertices)
    assert distance.max() < 0.01
    if frame == "head":
        centre = back.vertices.mean(axis=0)
        assert np.abs(centre[:2]).max() < 40 and -120 < centre[2] < 20   # mm around the eyes, not 0.6 m away
        assert back.vertices[:, 2].max() > 15                             # the nose points +z


def test_frame_errors_are_one_line(tmp_path):
    result = runner.invoke(app, ["mpeg4", "expression", "joy", "--face", str(tmp_path / "f.obj"), "-o",
                                 str(tmp_path / "e.glb"), "--frame", "camera"])
    assert result.exit_code == 2 and result.stderr.startswith("error: unknown --frame 'camera'; use head")
    assert result.stderr.count("\n") == 1


def test_transfer_glb_is_in_the_head_frame_of_the_registered_target(menpo_dir, james, tmp_path):
    from facereg.io import save_mesh
    from facereg.mesh import FaceMesh
    from facereg.registration.dataset import save_registration
    from facereg.registration.subdivide import register

    scan, _ = james
    registration = register(scan, read_landmarks(menpo_dir / "james.ljson"), levels=1)
    save_registration(tmp_path / "A0.obj", registration, scan)
    save_registration(tmp_path / "B0.obj", registration, scan)
    lift = registration.vertices.copy()
    lift[:, 1] += 3.0 * (registration.vertices[:, 1] > registration.vertices[:68, 1].mean())
    save_mesh(tmp_path / "A_lift.obj", FaceMesh(lift, registration.topology.faces))
    argv = ["transfer", "--source-neutral", str(tmp_path / "A0.obj"), "--source", str(tmp_path / "A_lift.obj"),
            "--target", str(tmp_path / "B0.obj")]
    result = runner.invoke(app, argv + ["-o", str(tmp_path / "head.glb"), "--no-mouth"])
    assert result.exit_code == 0 and "note:" not in result.stderr, result.output
    head = read_glb_morphs(tmp_path / "head.glb")
    # by default the mouth bag is attached: more vertices, the face's ones unchanged
    assert runner.invoke(app, argv + ["-o", str(tmp_path / "mouth.glb")]).exit_code == 0
    mouth = read_glb_morphs(tmp_path / "mouth.glb")
    assert len(mouth.vertices) > len(head.vertices)
    matrix = head_frame(registration.vertices[:68])
    expected = geometry.transform_points(registration.vertices, matrix)
    from scipy.spatial import cKDTree

    assert cKDTree(expected).query(head.vertices)[0].max() < 0.01
    assert np.linalg.norm(_eyes(expected[:68])) < 1e-6
    # displacements rotate with the face: their lengths are kept
    scan_frame = runner.invoke(app, argv + ["-o", str(tmp_path / "scan.glb"), "--frame", "scan", "--no-mouth"])
    assert scan_frame.exit_code == 0
    kept = read_glb_morphs(tmp_path / "scan.glb")
    assert np.allclose(np.linalg.norm(head.displacements, axis=2), np.linalg.norm(kept.displacements, axis=2),
                       atol=1e-4)
    assert not np.allclose(head.vertices, kept.vertices, atol=1.0)


def test_a_face_without_registration_keeps_its_frame_with_a_note(tmp_path):
    from test_export_cli import _grid

    from facereg.io import save_mesh
    from facereg.mesh import FaceMesh

    vertices, faces = _grid()
    for name, points in (("A0", vertices), ("A_up", vertices + [0.0, 2.0, 0.0]), ("B0", vertices)):
        save_mesh(tmp_path / f"{name}.obj", FaceMesh(points, faces))
    result = runner.invoke(app, ["transfer", "--source-neutral", str(tmp_path / "A0.obj"), "--source",
                                 str(tmp_path / "A_up.obj"), "--target", str(tmp_path / "B0.obj"), "-o",
                                 str(tmp_path / "t.glb")])
    assert result.exit_code == 0, result.output
    assert "note: kept the scan's frame" in result.stderr and "B0.obj: no .reg.npz sidecar" in result.stderr
    assert np.allclose(read_glb_morphs(tmp_path / "t.glb").vertices, vertices, atol=1e-3)
