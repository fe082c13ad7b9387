"""The side view's requests: the model (fitted onto the scan) and the morph preview, served only to
the token holder, only what the session holds; and the files `facereg correct --preview` accepts."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest

from facereg.errors import InputFileError
from facereg.export.gltf import read_glb_morphs
from facereg.mesh import FaceMesh
from facereg.viewer.demo_scene import demo_scene, write_demo_files
from facereg.viewer.server import CorrectionSession, serve
from facereg.viewer.session import open_session
from conftest import Client

SIDE_GETS = ["/api/model", "/api/model.bin", "/api/model-texture.jpg",
             "/api/preview", "/api/preview.bin", "/api/preview-texture.jpg"]


@pytest.fixture(scope="module")
def scene():
    return demo_scene(n=40)


def _serving(session):
    server = serve(session)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    return server


@pytest.fixture()
def side_client(scene, tmp_path):
    scan, landmarks, model, model_landmarks, preview = scene
    server = _serving(CorrectionSession(scan, landmarks, out_path=tmp_path / "out.json",
                                        model=(model, model_landmarks), preview=preview, preview_name="reg.glb"))
    yield Client(server), scene
    server.shutdown()
    server.server_close()


@pytest.mark.parametrize("path", SIDE_GETS)
def test_side_view_needs_the_token_and_answers_get_only(side_client, path):
    client, _ = side_client
    status, _, body = client.get(path, headers={"Cookie": None})
    assert status == 403 and json.loads(body)["error"].startswith("missing or wrong token")
    assert client.get(path)[0] == 200
    assert client.post(path)[0] == 404        # no action of that name: nothing to write through it


def test_model_arrays_are_the_model_moved_onto_the_scan(side_client):
    client, (scan, truth, model, model_landmarks, _) = side_client
    header = json.loads(client.get("/api/model")[2])
    blob = client.get("/api/model.bin")[2]
    n, k = header["vertex_count"], header["index_count"]
    floats = 3 + 3 + 2 * header["has_uv"] + 3 * header["has_colors"]
    assert len(blob) == 4 * (floats * n + k) and k == 3 * model.face_count
    positions = np.frombuffer(blob, "<f4", 3 * n).reshape(n, 3)
    normals = np.frombuffer(blob, "<f4", 3 * n, offset=12 * n).reshape(n, 3)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1, atol=1e-4)      # rotated, not scaled
    # The surface went the way the landmarks did: the fitted points lie on it, the unfitted ones not.
    faces = np.frombuffer(blob, "<u4", k, offset=4 * floats * n).reshape(-1, 3)
    moved = FaceMesh(positions.astype(float), faces.astype(np.int64))
    fitted = np.array(header["landmark_positions"])
    assert moved.closest_points(fitted).distance_mm.max() < 1e-3
    assert moved.closest_points(model_landmarks.positions).distance_mm.mean() > 20.0
    assert header["landmark_names"] == list(model_landmarks.names)
    assert 0 < header["fit"]["rms_mm"] < 5 and abs(header["fit"]["scale"] - 1) < 0.1


def test_preview_arrays_carry_every_morph_target(side_client):
    client, (*_, preview) = side_client
    header = json.loads(client.get("/api/preview")[2])
    blob = client.get("/api/preview.bin")[2]
    n, k, t = header["vertex_count"], header["index_count"], len(header["target_names"])
    assert header["name"] == "reg.glb" and header["target_names"] == ["smile"] and header["has_uv"]
    assert len(blob) == 4 * ((3 + 3 + 2) * n + k + 3 * n * t)
    displacements = np.frombuffer(blob, "<f4", 3 * n * t, offset=4 * (8 * n + k)).reshape(t, n, 3)
    assert np.allclose(displacements, preview.displacements, atol=1e-5)
    status, headers, jpeg = client.get("/api/preview-texture.jpg")
    assert status == 200 and headers["Content-Type"] == "image/jpeg" and jpeg[:3] == b"\xff\xd8\xff"


def test_without_a_model_or_preview_the_side_view_is_absent(running):
    client, _, _ = running
    header = json.loads(client.get("/api/mesh")[2])
    assert header["has_model"] is False and header["has_preview"] is False
    status, _, body = client.get("/api/model")
    assert status == 404
    assert json.loads(body)["error"] == "this session has no model (start with --model and --model-landmarks)"
    status, _, body = client.get("/api/preview.bin")
    assert status == 404 and json.loads(body)["error"] == "this session has no preview (start with --preview REG.glb)"


def test_open_session_reads_the_preview_glb_and_refuses_other_files(tmp_path):
    paths = write_demo_files(tmp_path)
    session = open_session(paths["scan"], paths["landmarks"], out_path=tmp_path / "fixed.json",
                           model_path=paths["model"], model_landmarks_path=paths["model_landmarks"],
                           preview_path=paths["preview"])
    assert session.side_view("preview")[0]["target_names"] == ["smile"]
    assert session.side_view("model")[0]["fit"]["shared_names"] == 68
    assert read_glb_morphs(paths["preview"]).displacements.shape[0] == 1
    with pytest.raises(InputFileError) as info:
        open_session(paths["scan"], paths["landmarks"], out_path=tmp_path / "fixed.json", preview_path=paths["scan"])
    assert info.value.message == "--preview takes a .glb (e.g. from facereg export)"
    with pytest.raises(InputFileError) as info:
        open_session(paths["scan"], paths["landmarks"], out_path=tmp_path / "fixed.json",
                     preview_path=tmp_path / "missing.glb")
    assert info.value.message == "file not found"
