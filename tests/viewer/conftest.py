"""A correction server running in-process on 127.0.0.1 (port 0) and a client that talks to it."""

from __future__ import annotations

import http.client
import json
import threading
from dataclasses import replace

import numpy as np
import pytest

from facereg.io.landmarks import Landmarks
from facereg.viewer.server import CorrectionSession, serve
from helpers import grid_mesh


class Client:
    """http.client requests with the session's cookie, this server's Origin and a JSON body by default."""

    def __init__(self, server):
        self.server = server
        self.port = server.server_address[1]
        self.origin = f"http://127.0.0.1:{self.port}"
        self.cookie = f"{server.cookie_name}={server.token}"

    def request(self, method, path, body=None, *, headers=None, raw: bytes | None = None):
        """(status, headers, body bytes); `headers` entries set to None are left out."""
        base = {"Cookie": self.cookie}
        if method == "POST":
            base.update({"Origin": self.origin, "Content-Type": "application/json"})
        base.update(headers or {})
        data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
        connection = http.client.HTTPConnection("127.0.0.1", self.port, timeout=30)
        try:
            connection.putrequest(method, path, skip_host="Host" in base, skip_accept_encoding=True)
            for key, value in base.items():
                if value is not None:
                    connection.putheader(key, value)
            if data is not None and "Content-Length" not in base:
                connection.putheader("Content-Length", str(len(data)))
            connection.endheaders(data)
            response = connection.getresponse()
            return response.status, dict(response.getheaders()), response.read()
        finally:
            connection.close()

    def get(self, path, **kwargs):
        return self.request("GET", path, **kwargs)

    def post(self, path, body=None, **kwargs):
        status, headers, data = self.request("POST", path, {} if body is None else body, **kwargs)
        return status, json.loads(data) if data else None


@pytest.fixture()
def running(tmp_path):
    """(client, session, rematch calls) for a 30x30 grid with 48 landmarks and a stand-in matcher."""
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
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield Client(server), session, calls
    server.shutdown()
    server.server_close()
