"""The correction tool's server: what the page gets, picking, moving, pinning, re-matching, saving."""

from __future__ import annotations

import json
import threading
import urllib.error
import urllib.request
from dataclasses import replace

import numpy as np
import pytest

from facereg.io.landmarks import Landmarks, read_landmarks
from facereg.viewer.server import CorrectionSession, serve
from helpers import grid_mesh


@pytest.fixture()
def running(tmp_path):
    mesh = grid_mesh(n=30)
    rng = np.random.default_rng(0)
    index = rng.choice(mesh.vertex_count, 48, replace=False)
    landmarks = Landmarks.from_scheme("facereg48", mesh.vertices[index], vertex_index=index,
                                      extras={"confidence": rng.uniform(0, 1, 48)})
    calls = []

    def rematch(current):
        calls.append(current.pinned.copy())
        # A stand-in matcher: moves every unpinned landmark 1 mm along x.
        moved = np.where(current.pinned[:, None], current.positions, current.positions + [1.0, 0, 0])
        return replace(current, positions=moved)

    session = CorrectionSession(mesh, landmarks, out_path=tmp_path / "fixed.json", rematch=rematch)
    server = serve(session)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}", session, calls
    server.shutdown()
    server.server_close()


def _get(url):
    with urllib.request.urlopen(url, timeout=10) as response:
        return response.status, response.read()


def _post(url, body):
    request = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST")
    try:
        with urllib.request.urlopen(request, timeout=10) as response:
            return response.status, json.loads(response.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def test_page_mesh_and_texture_are_served(running):
    base, session, _ = running
    status, page = _get(base + "/")
    assert status == 200 and b"viewer.js" in page
    status, body = _get(base + "/api/mesh")
    mesh = json.loads(body)
    # Seams are split for the GPU: more vertices than the mesh, the same triangles.
    assert len(mesh["faces"]) == 3 * session.mesh.face_count
    assert len(mesh["positions"]) // 3 > session.mesh.vertex_count
    assert _get(base + "/api/texture.png")[1][:8] == b"\x89PNG\r\n\x1a\n"


def test_pick_move_pin_rematch_save(running, tmp_path):
    base, session, calls = running
    target = session.mesh.vertices[100]
    status, hit = _post(base + "/api/pick", {"origin": (target + [0, 0, 200]).tolist(), "direction": [0, 0, -1]})
    assert status == 200 and hit["hit"]
    assert np.linalg.norm(np.array(hit["point"]) - target) < 1e-6
    _, moved = _post(base + "/api/move", {"index": 5, "point": hit["point"]})
    assert moved["pinned"][5] is True and sum(moved["pinned"]) == 1
    assert np.allclose(moved["positions"][5], target, atol=1e-4)
    _, after = _post(base + "/api/rematch", {})
    assert calls and calls[0][5] and calls[0].sum() == 1
    assert np.allclose(after["positions"][5], target, atol=1e-4)          # pinned stays put
    assert not np.allclose(after["positions"][6], moved["positions"][6])  # the rest re-matched
    _, saved = _post(base + "/api/save", {})
    written = read_landmarks(saved["path"])
    assert written.pinned[5] and written.pinned.sum() == 1
    assert np.allclose(written.positions[5], target, atol=1e-4)


def test_pick_that_misses_and_bad_requests(running):
    base, _, _ = running
    _, miss = _post(base + "/api/pick", {"origin": [0, 0, 500], "direction": [0, 0, 1]})
    assert miss == {"hit": False}
    status, error = _post(base + "/api/move", {"index": 99, "point": [0, 0, 0]})
    assert status == 400 and error["error"] == "no landmark 99; there are 48"
    status, error = _post(base + "/api/move", {"point": [0, 0, 0]})
    assert status == 400 and error["error"].startswith("bad request")


def test_session_from_files_rematches_around_pins(menpo_dir, tmp_path):
    from facereg.viewer.session import open_session

    session = open_session(menpo_dir / "james.obj", menpo_dir / "james.ljson",
                           model_path=menpo_dir / "template.ply", model_landmarks_path=menpo_dir / "template.ljson")
    assert session.out_path == menpo_dir / "james.corrected.json"
    session.out_path = tmp_path / "fixed.json"
    truth = session.landmarks.positions.copy()
    session.move(36, truth[36])
    session.move(45, truth[45])
    pinned_at = session.landmarks.positions[[36, 45]].copy()   # snapped onto the surface
    assert np.linalg.norm(pinned_at - truth[[36, 45]], axis=1).max() < 0.5
    payload = session.rematch()
    positions = np.array(payload["positions"])
    assert np.array_equal(session.landmarks.positions[[36, 45]], pinned_at)   # pins kept exactly
    assert payload["pinned"][36] and payload["pinned"][45] and sum(payload["pinned"]) == 2
    assert np.median(np.linalg.norm(positions - truth, axis=1)) < 15.0     # the rest matched near the face


def test_session_refuses_to_overwrite_its_input(menpo_dir, tmp_path):
    from facereg.errors import InputFileError
    from facereg.viewer.session import open_session

    with pytest.raises(InputFileError) as info:
        open_session(menpo_dir / "james.obj", menpo_dir / "james.ljson", out_path=menpo_dir / "james.ljson")
    assert info.value.message == "the output would overwrite the input landmarks; pass another -o"
