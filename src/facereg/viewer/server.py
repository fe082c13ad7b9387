"""The correction tool's HTTP server: mesh and landmarks out, picks and re-matching in.

Endpoints (all JSON unless noted), served on 127.0.0.1 only:

``GET /``                 the page (static/index.html, static/viewer.js)
``GET /api/mesh``         positions (n', 3) mm, normals, uv (n', 2), faces, split at UV seams
``GET /api/texture.png``  the scan's texture (404 without one)
``GET /api/landmarks``    names, positions, pinned, confidence
``POST /api/pick``        {origin, direction} -> first surface hit {point, vertex} or {hit: false}
``POST /api/move``        {index, point} -> landmark index moves there and is pinned
``POST /api/unpin``       {index}
``POST /api/rematch``     re-run the matcher with the pinned landmarks (when a model is given)
``POST /api/save``        write the landmark file; returns {path}
"""

from __future__ import annotations

import json
import threading
from dataclasses import replace
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Callable

import numpy as np

from facereg.errors import FaceRegError
from facereg.geometry import split_uv_seams
from facereg.io.image import png_bytes
from facereg.io.landmarks import Landmarks, write_landmarks
from facereg.mesh import FaceMesh

Rematch = Callable[[Landmarks], Landmarks]


class CorrectionSession:
    """State of one correction: the scan, its landmarks, and how to re-match and save them.

    Parameters
    ----------
    mesh : FaceMesh
        The scan being corrected (mm).
    landmarks : Landmarks
        Landmarks on `mesh` (e.g. the matcher's output, with a 'confidence' extra).
    out_path : Path
        Where "Save" writes (.json, .pp or .ljson by extension; .pp/.ljson in the mesh's unit).
    rematch : callable, optional
        Takes the current landmarks (pinned flags set) and returns new ones; None disables re-matching.
    """

    def __init__(self, mesh: FaceMesh, landmarks: Landmarks, *, out_path: Path,
                 rematch: Rematch | None = None):
        self.mesh = mesh
        self.landmarks = landmarks
        self.out_path = Path(out_path)
        self.rematch_function = rematch
        self.lock = threading.Lock()

    # -- data for the page ----------------------------------------------------------------------
    def mesh_payload(self) -> dict:
        mesh = self.mesh
        if mesh.uv is not None:
            faces, source_vertex, source_uv = split_uv_seams(mesh.faces, mesh.face_uv)
            uv = mesh.uv[source_uv]
        else:
            faces, source_vertex, uv = mesh.faces, np.arange(mesh.vertex_count), None
        colors = None
        if mesh.texture is None and mesh.vertex_rgb is not None:
            colors = mesh.vertex_rgb[source_vertex]
        return {
            "positions": np.round(mesh.vertices[source_vertex], 4).ravel().tolist(),
            "normals": np.round(mesh.vertex_normals[source_vertex], 4).ravel().tolist(),
            "uv": None if uv is None else np.round(uv, 6).ravel().tolist(),
            "colors": None if colors is None else np.round(colors, 3).ravel().tolist(),
            "faces": faces.ravel().tolist(),
            "has_texture": mesh.texture is not None,
            "name": Path(mesh.name).name,
        }

    def landmarks_payload(self) -> dict:
        lm = self.landmarks
        confidence = lm.extras.get("confidence")
        return {
            "names": list(lm.names),
            "positions": np.round(lm.positions, 4).tolist(),
            "pinned": lm.pinned.tolist(),
            "confidence": None if confidence is None else np.round(confidence.astype(float), 3).tolist(),
            "can_rematch": self.rematch_function is not None,
            "out_path": str(self.out_path),
        }

    def texture_png(self) -> bytes | None:
        if self.mesh.texture is None:
            return None
        return png_bytes(self.mesh.texture)

    # -- edits ------------------------------------------------------------------------------------
    def pick(self, origin, direction) -> dict:
        hits = self.mesh.cast_rays(np.asarray(origin, float)[None], np.asarray(direction, float)[None])
        if not hits.hit[0]:
            return {"hit": False}
        point = hits.points[0]
        vertex = int(self.mesh.kdtree.query(point)[1])
        return {"hit": True, "point": point.tolist(), "vertex": vertex}

    def move(self, index: int, point) -> dict:
        with self.lock:
            lm = self.landmarks
            if not 0 <= index < len(lm):
                raise FaceRegError(f"no landmark {index}; there are {len(lm)}")
            closest = self.mesh.closest_points(np.asarray(point, float)[None])
            positions = lm.positions.copy()
            positions[index] = closest.points[0]
            vertex_index = lm.vertex_index.copy()
            vertex_index[index] = int(self.mesh.kdtree.query(closest.points[0])[1])
            pinned = lm.pinned.copy()
            pinned[index] = True
            self.landmarks = replace(lm, positions=positions, vertex_index=vertex_index, pinned=pinned)
        return self.landmarks_payload()

    def unpin(self, index: int) -> dict:
        with self.lock:
            pinned = self.landmarks.pinned.copy()
            pinned[index] = False
            self.landmarks = replace(self.landmarks, pinned=pinned)
        return self.landmarks_payload()

    def rematch(self) -> dict:
        if self.rematch_function is None:
            raise FaceRegError("re-matching needs the model mesh and its landmarks (--model, --model-landmarks)")
        with self.lock:
            pinned = self.landmarks.pinned.copy()
            result = self.rematch_function(self.landmarks)
            # The matcher must keep pinned landmarks; keep the flags so they stay pinned here too.
            self.landmarks = replace(result, pinned=pinned | result.pinned)
        return self.landmarks_payload()

    def save(self) -> dict:
        with self.lock:
            suffix = self.out_path.suffix.lower()
            unit = self.mesh.source_unit if suffix in (".pp", ".ljson") else "mm"
            write_landmarks(self.out_path, self.landmarks, unit=unit, mesh_name=Path(self.mesh.name).name)
        return {"path": str(self.out_path)}


def _static(name: str) -> bytes:
    return resources.files("facereg.viewer").joinpath("static", name).read_bytes()


def make_handler(session: CorrectionSession):
    """A request handler class bound to `session`."""

    class Handler(BaseHTTPRequestHandler):
        server_version = "facereg-correct"

        def log_message(self, format, *args):   # keep the terminal quiet; errors are sent as JSON
            return

        def _send(self, status: int, body: bytes, content_type: str) -> None:
            self.send_response(status)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, payload, status: int = 200) -> None:
            self._send(status, json.dumps(payload).encode(), "application/json")

        def do_GET(self):
            routes = {
                "/": lambda: self._send(200, _static("index.html"), "text/html; charset=utf-8"),
                "/viewer.js": lambda: self._send(200, _static("viewer.js"), "text/javascript"),
                "/api/mesh": lambda: self._json(session.mesh_payload()),
                "/api/landmarks": lambda: self._json(session.landmarks_payload()),
            }
            path = self.path.split("?")[0]
            if path in routes:
                routes[path]()
            elif path == "/api/texture.png":
                png = session.texture_png()
                if png is None:
                    self._json({"error": "this mesh has no texture"}, HTTPStatus.NOT_FOUND)
                else:
                    self._send(200, png, "image/png")
            else:
                self._json({"error": f"no such page {path}"}, HTTPStatus.NOT_FOUND)

        def do_POST(self):
            length = int(self.headers.get("Content-Length", 0) or 0)
            try:
                body = json.loads(self.rfile.read(length) or b"{}")
                actions = {
                    "/api/pick": lambda: session.pick(body["origin"], body["direction"]),
                    "/api/move": lambda: session.move(int(body["index"]), body["point"]),
                    "/api/unpin": lambda: session.unpin(int(body["index"])),
                    "/api/rematch": session.rematch,
                    "/api/save": session.save,
                }
                if self.path not in actions:
                    self._json({"error": f"no such action {self.path}"}, HTTPStatus.NOT_FOUND)
                    return
                self._json(actions[self.path]())
            except FaceRegError as exc:
                self._json({"error": str(exc)}, HTTPStatus.BAD_REQUEST)
            except (KeyError, ValueError, TypeError, json.JSONDecodeError) as exc:
                self._json({"error": f"bad request: {exc}"}, HTTPStatus.BAD_REQUEST)

    return Handler


def serve(session: CorrectionSession, *, port: int = 0) -> ThreadingHTTPServer:
    """A server for `session` on 127.0.0.1 (port 0 = any free port); call serve_forever() on it."""
    return ThreadingHTTPServer(("127.0.0.1", port), make_handler(session))
