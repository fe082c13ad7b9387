"""Stopping `facereg correct` from the terminal (q) or the page (Quit), asking to save first."""

from __future__ import annotations

import io
import threading

import numpy as np

from facereg.io.landmarks import Landmarks, read_landmarks
from facereg.viewer.server import CorrectionSession, serve
from facereg.viewer.terminal import serve_until_quit
from helpers import grid_mesh


def _session(tmp_path, *, dirty: bool):
    mesh = grid_mesh(n=10, textured=False)
    landmarks = Landmarks("custom", ("a", "b"), mesh.vertices[[0, 50]], vertex_index=[0, 50])
    session = CorrectionSession(mesh, landmarks, out_path=tmp_path / "out.json")
    if dirty:
        session.move(0, mesh.vertices[11])
    return session


def _run(session, keys: str) -> list[str]:
    said = []
    server = serve(session)
    done = threading.Event()

    def run():
        serve_until_quit(server, say=said.append, stdin=io.StringIO(keys))
        done.set()

    threading.Thread(target=run, daemon=True).start()
    assert done.wait(timeout=30), "the server did not stop"
    return said


def test_q_with_unsaved_changes_asks_and_yes_saves(tmp_path):
    session = _session(tmp_path, dirty=True)
    said = _run(session, "q\ny\n")
    assert said[0] == f"save the changes to {tmp_path / 'out.json'}? [y]es / [n]o / [c]ancel "
    assert said[-1] == f"saved {tmp_path / 'out.json'}"
    assert np.allclose(read_landmarks(tmp_path / "out.json").positions[0], session.mesh.vertices[11])


def test_cancel_keeps_serving_and_no_quits_without_writing(tmp_path):
    said = _run(_session(tmp_path, dirty=True), "q\nc\nq\nn\n")
    assert said[1] == "still running; q to stop"
    assert said[-1] == f"stopped; the unsaved changes were not written to {tmp_path / 'out.json'}"
    assert not (tmp_path / "out.json").exists()


def test_q_without_changes_stops_at_once(tmp_path):
    assert _run(_session(tmp_path, dirty=False), "x\nq\n") == ["stopped"]
    assert not (tmp_path / "out.json").exists()


def test_the_pages_quit_with_save_stops_the_server(tmp_path):
    import http.client
    import json

    session = _session(tmp_path, dirty=True)
    server = serve(session)
    said, done = [], threading.Event()
    threading.Thread(target=lambda: (serve_until_quit(server, say=said.append, stdin=io.StringIO("")), done.set()),
                     daemon=True).start()
    port = server.server_address[1]
    connection = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    connection.request("POST", "/api/quit", body=json.dumps({"save": True}),
                       headers={"Cookie": f"{server.cookie_name}={server.token}", "Origin": f"http://127.0.0.1:{port}",
                                "Content-Type": "application/json"})
    reply = json.loads(connection.getresponse().read())
    assert reply == {"stopped": True, "saved": str(tmp_path / "out.json"), "dirty": False}
    assert done.wait(timeout=30)
    assert said == [f"saved {tmp_path / 'out.json'}"]
    assert (tmp_path / "out.json").exists()
