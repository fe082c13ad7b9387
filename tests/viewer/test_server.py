"""The correction tool's server: what the page gets, picking, moving, pinning, re-matching, saving."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from facereg.io.landmarks import Landmarks, read_landmarks
from facereg.viewer.server import CorrectionSession
from helpers import grid_mesh


def test_page_mesh_and_texture_are_served(running):
    client, session, _ = running
    status, _, page = client.get("/")
    assert status == 200 and b"viewer.js" in page
    _, _, header = client.get("/api/mesh")
    header = json.loads(header)
    _, _, blob = client.get("/api/mesh.bin")
    n, k = header["vertex_count"], header["index_count"]
    # Seams are split for the GPU: more vertices than the mesh, the same triangles.
    assert k == 3 * session.mesh.face_count and n > session.mesh.vertex_count
    floats = 3 + 3 + 2 * header["has_uv"] + 3 * header["has_colors"]
    assert len(blob) == 4 * (floats * n + k)
    positions = np.frombuffer(blob, "<f4", 3 * n).reshape(n, 3)
    faces = np.frombuffer(blob, "<u4", k, offset=4 * floats * n).reshape(-1, 3)
    assert faces.max() == n - 1
    # The triangles are the mesh's, in mm.
    assert np.allclose(np.sort(positions[faces[0]], axis=0), np.sort(session.mesh.vertices[session.mesh.faces[0]], axis=0),
                       atol=1e-4)
    status, headers, jpeg = client.get("/api/texture.jpg")
    assert status == 200 and headers["Content-Type"] == "image/jpeg" and jpeg[:3] == b"\xff\xd8\xff"


def test_texture_is_encoded_once(running, monkeypatch):
    client, session, _ = running
    first = client.get("/api/texture.jpg")[2]
    monkeypatch.setattr("PIL.Image.Image.save", lambda *a, **k: pytest.fail("texture encoded again"))
    assert client.get("/api/texture.jpg")[2] == first
    assert client.get("/api/texture-preview.jpg")[0] == 200


def test_texture_is_a_faithful_jpeg_and_the_preview_a_small_one(tmp_path):
    import io

    from PIL import Image

    mesh = grid_mesh(n=10)
    texture = np.asarray(Image.fromarray(mesh.texture).resize((2400, 1600), Image.BICUBIC))
    mesh = replace(mesh, texture=texture)
    landmarks = Landmarks("custom", ("a",), mesh.vertices[:1])
    session = CorrectionSession(mesh, landmarks, out_path=tmp_path / "o.json")
    full = np.asarray(Image.open(io.BytesIO(session.texture_jpeg())), dtype=float)
    preview = Image.open(io.BytesIO(session.texture_jpeg(preview=True)))
    assert full.shape == texture.shape and np.abs(full - texture).mean() < 3.0     # grey levels of 255
    assert preview.size == (1024, 683)


def test_pick_move_pin_rematch_save(running, tmp_path):
    client, session, calls = running
    target = session.mesh.vertices[100]
    status, hit = client.post("/api/pick", {"origin": (target + [0, 0, 200]).tolist(), "direction": [0, 0, -1]})
    assert status == 200 and hit["hit"]
    assert np.linalg.norm(np.array(hit["point"]) - target) < 1e-6
    _, moved = client.post("/api/move", {"index": 5, "point": hit["point"]})
    assert moved["pinned"][5] is True and sum(moved["pinned"]) == 1 and moved["dirty"]
    assert np.allclose(moved["positions"][5], target, atol=1e-4)
    _, after = client.post("/api/rematch")
    assert calls and calls[0][5] and calls[0].sum() == 1
    assert np.allclose(after["positions"][5], target, atol=1e-4)          # pinned stays put
    assert not np.allclose(after["positions"][6], moved["positions"][6])  # the rest re-matched
    _, saved = client.post("/api/save")
    assert saved["dirty"] is False
    written = read_landmarks(saved["path"])
    assert written.pinned[5] and written.pinned.sum() == 1
    assert np.allclose(written.positions[5], target, atol=1e-4)
    assert np.allclose(written.positions, after["positions"], atol=1e-4)


def test_undo_redo_over_moves_accepts_and_rematches(running, tmp_path):
    client, session, _ = running
    start = session.landmarks.positions.copy()
    assert client.post("/api/undo") == (400, {"error": "nothing to undo"})
    target = session.mesh.vertices[200].tolist()
    client.post("/api/move", {"index": 3, "point": target})
    client.post("/api/accept", {"index": 7})
    _, rerun = client.post("/api/rematch")
    assert rerun["can_undo"] and not rerun["can_redo"]
    _, back = client.post("/api/undo")                       # undo the re-run
    assert back["pinned"][7] and np.allclose(back["positions"][8], start[8], atol=1e-3)
    _, back = client.post("/api/undo")                       # undo the accept
    assert not back["pinned"][7] and back["pinned"][3]
    _, back = client.post("/api/undo")                       # undo the move
    assert np.allclose(back["positions"], start, atol=1e-3) and not any(back["pinned"]) and not back["dirty"]
    _, forward = client.post("/api/redo")
    assert np.allclose(forward["positions"][3], target, atol=1e-3) and forward["pinned"][3]
    client.post("/api/save")
    written = read_landmarks(tmp_path / "fixed.json")
    assert np.allclose(written.positions[3], target, atol=1e-3) and written.pinned.tolist() == forward["pinned"]


def test_visible_hides_points_behind_the_surface(tmp_path):
    from facereg.mesh import FaceMesh

    sheet = grid_mesh(n=20, textured=False)
    # Two parallel sheets 50 mm apart; the landmarks sit on the lower one.
    two = FaceMesh(np.concatenate([sheet.vertices, sheet.vertices + [0, 0, 50]]),
                   np.concatenate([sheet.faces, sheet.faces + sheet.vertex_count]))
    index = np.arange(40, 360, 40)
    landmarks = Landmarks("custom", tuple(f"p{i}" for i in index), sheet.vertices[index], vertex_index=index)
    session = CorrectionSession(two, landmarks, out_path=tmp_path / "out.json")
    assert not any(session.visible([0.0, 0.0, 400.0])["visible"])     # the upper sheet hides them
    assert all(session.visible([0.0, 0.0, -400.0])["visible"])        # nothing between


def test_pick_that_misses_and_bad_requests(running):
    client, _, _ = running
    _, miss = client.post("/api/pick", {"origin": [0, 0, 500], "direction": [0, 0, 1]})
    assert miss == {"hit": False}
    status, error = client.post("/api/move", {"index": 99, "point": [0, 0, 0]})
    assert status == 400 and error["error"] == "no landmark 99; there are 48"
    status, error = client.post("/api/move", {"point": [0, 0, 0]})
    assert status == 400 and error["error"] == "/api/move needs index"


def test_session_from_files_rematches_around_pins(menpo_dir, tmp_path):
    from facereg.viewer.session import open_session

    session = open_session(menpo_dir / "james.obj", menpo_dir / "james.ljson", out_path=tmp_path / "fixed.json",
                           model_path=menpo_dir / "template.ply", model_landmarks_path=menpo_dir / "template.ljson")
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
    assert info.value.message == "is the input landmarks, an input: it must not be overwritten; pass another -o"
    for option, what in (("model_path", "the model"), ("model_landmarks_path", "the model's landmarks")):
        with pytest.raises(InputFileError) as info:
            open_session(menpo_dir / "james.obj", menpo_dir / "james.ljson", out_path=tmp_path / "m.ljson",
                         **{"model_path": menpo_dir / "template.ply", "model_landmarks_path": menpo_dir / "template.ljson",
                            option: tmp_path / "m.ljson"})
        assert info.value.message == f"is {what}, an input: it must not be overwritten; pass another -o"
    (tmp_path / "link.json").symlink_to(menpo_dir / "james.ljson")
    with pytest.raises(InputFileError, match="is the input landmarks, an input"):
        open_session(menpo_dir / "james.obj", menpo_dir / "james.ljson", out_path=tmp_path / "link.json")
    with pytest.raises(InputFileError, match="not a landmark file name; give -o a .json, .pp, .ljson name"):
        open_session(menpo_dir / "james.obj", menpo_dir / "james.ljson", out_path=menpo_dir / "james.obj")


def test_rematch_moves_unpinned_points_only_where_the_cost_is_lower(tmp_path):
    mesh = grid_mesh(n=20)
    index = np.arange(0, 400, 50)[:8]
    old_cost = np.full(8, 1.0)
    landmarks = Landmarks("custom", tuple(f"p{i}" for i in range(8)), mesh.vertices[index], vertex_index=index,
                          pinned=[True] + [False] * 7, extras={"cost": old_cost, "confidence": np.full(8, 0.5)})
    new_cost = np.array([0.0, 0.5, 2.0, 0.5, 2.0, 0.9, 1.0, 3.0])   # better at 1, 3, 5

    def rematch(current):
        return replace(current, positions=current.positions + [2.0, 0, 0], pinned=current.pinned,
                       extras={"cost": new_cost, "confidence": np.full(8, 0.9)})

    session = CorrectionSession(mesh, landmarks, out_path=tmp_path / "out.json", rematch=rematch)
    payload = session.rematch()
    moved = np.linalg.norm(np.array(payload["positions"]) - landmarks.positions, axis=1) > 1.0
    assert np.flatnonzero(moved).tolist() == [1, 3, 5]
    assert payload["rematch"] == {"moved": 3, "kept": 4, "by_cost": True}
    assert payload["confidence"] == [0.5, 0.9, 0.5, 0.9, 0.5, 0.9, 0.5, 0.5]
    assert session.landmarks.extras["cost"].tolist() == [1.0, 0.5, 1.0, 0.5, 1.0, 0.9, 1.0, 1.0]
    session.undo()
    assert np.array_equal(session.landmarks.positions, landmarks.positions)


def test_marking_session_places_without_pinning_and_saves_only_when_complete(tmp_path):
    from facereg.viewer.server import RequestError

    mesh = grid_mesh(n=20)
    session = CorrectionSession(mesh, Landmarks("custom", ("a", "b", "c"), np.full((3, 3), np.nan)),
                                out_path=tmp_path / "m.json", mode="mark")
    payload = session.landmarks_payload()
    assert payload["positions"] == [None, None, None] and payload["placed"] == [False] * 3
    assert json.dumps(payload)         # no NaN in what the page gets
    assert session.visible([0.0, 0.0, 300.0])["visible"] == [False] * 3
    with pytest.raises(RequestError, match="b is not placed yet; click the surface to place it"):
        session.accept(1)
    session.move(0, mesh.vertices[10])
    payload = session.move(2, mesh.vertices[30])
    assert payload["placed"] == [True, False, True] and payload["pinned"] == [False] * 3
    with pytest.raises(RequestError) as info:
        session.save()
    assert str(info.value) == "1 of 3 points are not placed yet (next: b); place them before saving"
    assert not (tmp_path / "m.json").exists()
    session.move(1, mesh.vertices[20])
    session.save()
    saved = read_landmarks(tmp_path / "m.json")
    assert saved.names == ("a", "b", "c")
    assert np.allclose(saved.positions, mesh.vertices[[10, 20, 30]])


def test_marking_edits_the_point_list_undoably(tmp_path):
    from facereg.viewer.server import RequestError

    mesh = grid_mesh(n=20)
    session = CorrectionSession(mesh, Landmarks("custom", ("a", "b", "c"), np.full((3, 3), np.nan)),
                                out_path=tmp_path / "m.json", mode="mark")
    session.move(1, mesh.vertices[20])
    assert session.add_point(" d ", 0)["names"] == ["a", "d", "b", "c"]
    assert session.rename_point(3, "chin")["names"] == ["a", "d", "b", "chin"]
    payload = session.move_point(2, 0)                     # b, placed, goes first and keeps its position
    assert payload["names"] == ["b", "a", "d", "chin"] and payload["placed"] == [True, False, False, False]
    assert session.delete_point(1)["names"] == ["b", "d", "chin"]
    for bad, message in ((lambda: session.add_point("b", 0), "there is already a point called b"),
                         (lambda: session.rename_point(0, "x\ny"), "a point name must be 1 to 100 characters on one line"),
                         (lambda: session.add_point("", 0), "a point name must be 1 to 100 characters on one line"),
                         (lambda: session.delete_point(3), "no landmark 3; there are 3"),
                         (lambda: session.move_point(0, -1), "no landmark -1; there are 3")):
        with pytest.raises(RequestError) as info:
            bad()
        assert str(info.value) == message
    for _ in range(4):
        session.undo()
    assert session.landmarks.names == ("a", "b", "c") and session.placed.tolist() == [False, True, False]
    correcting = CorrectionSession(mesh, Landmarks("custom", ("a",), mesh.vertices[:1]), out_path=tmp_path / "c.json")
    with pytest.raises(RequestError, match="only while marking"):
        correcting.add_point("b", 0)


def test_schematic_reference_for_ibug_names_only(tmp_path):
    from facereg.schemes import SCHEMES, schematic_ibug68_mm

    mesh = grid_mesh(n=10)
    names = (SCHEMES["ibug68"].names[30], "my_point", SCHEMES["ibug68"].names[8])
    session = CorrectionSession(mesh, Landmarks("custom", names, mesh.vertices[:3]), out_path=tmp_path / "o.json")
    schematic = session.landmarks_payload()["schematic"]
    assert schematic[1] is None
    assert np.allclose(schematic[0], schematic_ibug68_mm()[30], atol=0.05)
    assert np.allclose(schematic[2], schematic_ibug68_mm()[8], atol=0.05)
    other = CorrectionSession(mesh, Landmarks("custom", ("a",), mesh.vertices[:1]), out_path=tmp_path / "o.json")
    assert other.landmarks_payload()["schematic"] is None
