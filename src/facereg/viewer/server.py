"""The correction tool's HTTP server: mesh and landmarks out, picks, edits and re-matching in.

Endpoints, served on 127.0.0.1 only, to a client holding the session's token:

``GET /?token=T``         sets the token cookie and redirects to ``/`` (the URL printed at start)
``GET /``                 the page (static/index.html, static/viewer.js)
``GET /api/mesh``         {vertex_count, index_count, has_uv, has_colors, has_texture, name}
``GET /api/mesh.bin``     little-endian float32 positions (n', 3) mm, normals (n', 3), uv (n', 2) if
                          has_uv, colours (n', 3) if has_colors, then uint32 faces; split at UV seams
``GET /api/texture.jpg``  the scan's texture, JPEG-encoded once (404 without one)
``GET /api/texture-preview.jpg``  the same at most TEXTURE_PREVIEW_PX a side (shown while the full loads)
``GET /api/landmarks``    names, positions, pinned, confidence, dirty, can_undo, can_redo
``GET /api/model``        (with a model) the same header plus the model's landmarks, all moved onto
                          the scan by a similarity fit of the landmarks they share (the side view)
``GET /api/model.bin``, ``GET /api/model-texture.jpg``   its arrays (as mesh.bin) and texture
``GET /api/preview``      (with a preview GLB) the header plus ``target_names``
``GET /api/preview.bin``  its arrays (as mesh.bin), then float32 displacements (t, n', 3) mm
``GET /api/preview-texture.jpg``   its texture
``POST /api/pick``        {origin, direction} -> first surface hit {point, vertex} or {hit: false}
``POST /api/visible``     {eye} -> {visible: [bool]}: landmarks not hidden by the surface from eye
``POST /api/move``        {index, point} -> landmark index moves there and is pinned
``POST /api/accept``      {index} -> pinned where it is
``POST /api/unpin``       {index}
``POST /api/rematch``     re-run the matcher with the pinned landmarks (when a model is given)
``POST /api/undo``, ``POST /api/redo``   step through the edit history (moves, pins, re-runs)
``POST /api/save``        write the landmark file given at start; returns {path}
``POST /api/add``, ``/api/rename``, ``/api/delete``, ``/api/reorder``   the point list, while marking
``POST /api/quit``        {save: bool} -> saves if asked, then stops the server
``POST /api/next``        {save: bool} (batch review) -> saves if asked, then serves the next scan

Security (a page of any other site open in the same browser must not read the scan or write
files): a random token (URL once, then an HttpOnly SameSite=Strict cookie); Host must name this
server (DNS rebinding); every POST must come from this origin (CSRF) and be JSON
(``application/json``, at most :data:`MAX_BODY_BYTES`, finite numbers only); a request must arrive
within :data:`REQUEST_DEADLINE_S` (a silent client cannot hold a thread); indices are bounds-checked.
"""

from __future__ import annotations

import hmac
import io
import json
import secrets
import socket
import sys
import threading
import traceback
from dataclasses import replace
from http import HTTPStatus
from http.cookies import CookieError, SimpleCookie
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Callable
from urllib.parse import parse_qs, urlsplit

import numpy as np
from PIL import Image

from facereg.errors import FaceRegError
from facereg.geometry import split_uv_seams
from facereg.io.landmarks import Landmarks, write_landmarks
from facereg.mesh import FaceMesh

Rematch = Callable[[Landmarks], Landmarks]

#: Largest request body accepted (the biggest real request, a move, is under 200 bytes).
MAX_BODY_BYTES = 1 << 20
#: Seconds a client has to send its whole request (headers and body) before it is hung up on.
REQUEST_DEADLINE_S = 10.0
#: Seconds a single socket read may wait.
SOCKET_TIMEOUT_S = 5.0
#: JPEG quality of the served texture (visually lossless for a landmarking view, 5-10x smaller than PNG).
TEXTURE_JPEG_QUALITY = 90
#: Longest side (px) of the preview texture the page shows first, while the full one loads.
TEXTURE_PREVIEW_PX = 1024
#: Largest accepted coordinate (mm) in a request: far outside any scan, well inside float range.
MAX_COORDINATE_MM = 1e7
#: Undo steps kept.
HISTORY_LIMIT = 200

_SIDE_ROUTES = {f"/api/{name}{suffix}": (name, part) for name in ("model", "preview")
                for suffix, part in (("", "header"), (".bin", "arrays"), ("-texture.jpg", "texture"))}

_CLIENT_GONE = (BrokenPipeError, ConnectionResetError, ConnectionAbortedError, TimeoutError)


class RequestError(FaceRegError):
    """A request the page (or another client) got wrong: answered 400 with the message."""


def _as_index(value, count: int) -> int:
    # bool is an int subclass; true/false are not indices.
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise RequestError(f"index must be an integer, got {json.dumps(value)[:40]}")
    if not 0 <= value < count:
        raise RequestError(f"no landmark {value}; there are {count}")
    return int(value)


def _as_vector(value, name: str) -> np.ndarray:
    if (not isinstance(value, (list, tuple, np.ndarray)) or len(value) != 3
            or not all(isinstance(v, (int, float, np.number)) and not isinstance(v, bool) for v in value)):
        raise RequestError(f"{name} must be a list of 3 numbers")
    vector = np.asarray(value, dtype=float)
    if not np.isfinite(vector).all() or np.abs(vector).max() > MAX_COORDINATE_MM:
        raise RequestError(f"{name} must be finite and within {MAX_COORDINATE_MM:g} mm")
    return vector


class CorrectionSession:
    """State of one correction: the scan, its landmarks, the edit history, how to re-match and save.

    Parameters
    ----------
    mesh : FaceMesh
        The scan being corrected (mm).
    landmarks : Landmarks
        Landmarks on `mesh` (e.g. the matcher's output, with a 'confidence' extra).
    out_path : Path
        Where "Save" writes (.json, .pp or .ljson by extension; .pp/.ljson in the mesh's unit). Fixed
        for the session: no request can name another path.
    rematch : callable, optional
        Takes the current landmarks (pinned flags set) and returns new ones; None disables re-matching.
    mode : {"correct", "mark"}
        "mark": annotation from scratch (``facereg mark``): landmarks whose position is NaN are not
        placed yet, placing one does not pin it, and Save refuses until every one is placed.
    model : (FaceMesh, Landmarks), optional
        The model and its landmarks, shown beside the scan (the point with the selected landmark's
        name highlighted); moved onto the scan by a similarity fit of the shared landmark names.
    preview : GlbMorphs, optional
        A registered mesh with morph targets (:func:`facereg.export.gltf.read_glb_morphs`), shown
        beside the scan with a weight slider per target; `preview_name` is its file name.
    """

    def __init__(self, mesh: FaceMesh, landmarks: Landmarks, *, out_path: Path,
                 rematch: Rematch | None = None, mode: str = "correct",
                 model: tuple[FaceMesh, Landmarks] | None = None, preview=None,
                 preview_name: str = "preview.glb"):
        if mode not in ("correct", "mark"):
            raise ValueError(f"mode must be 'correct' or 'mark', got {mode!r}")
        self.mode = mode
        self.mesh = mesh
        self.out_path = Path(out_path)
        self.rematch_function = rematch
        self.lock = threading.RLock()
        self._history: list[Landmarks] = [landmarks]
        self._position = 0
        self._saved: Landmarks | None = None     # the state last written, None before any save
        self._mesh_header: dict | None = None
        self._mesh_bytes: bytes | None = None
        self._texture_jpeg: bytes | None = None
        self._texture_preview_jpeg: bytes | None = None
        self.model = model
        self.preview = preview
        self.preview_name = preview_name
        self._side: dict[str, tuple[dict, bytes, bytes | None]] = {}   # name -> (header, arrays, JPEG)

    @property
    def landmarks(self) -> Landmarks:
        return self._history[self._position]

    @landmarks.setter
    def landmarks(self, value: Landmarks) -> None:
        self._commit(value)

    @property
    def dirty(self) -> bool:
        """True when the current landmarks differ from the last saved ones (or from the input, unsaved)."""
        return self.landmarks is not (self._saved if self._saved is not None else self._history[0])

    def _commit(self, landmarks: Landmarks) -> None:
        with self.lock:
            del self._history[self._position + 1:]
            self._history.append(landmarks)
            if len(self._history) > HISTORY_LIMIT:
                del self._history[0]
            self._position = len(self._history) - 1

    # -- data for the page ----------------------------------------------------------------------
    def prepare(self) -> None:
        """Encode the mesh and texture for the page once (the server calls this before it listens)."""
        with self.lock:
            if self._mesh_bytes is None:
                self._mesh_header, self._mesh_bytes = self._encode_mesh()
            if self._texture_jpeg is None and self.mesh.texture is not None:
                image = Image.fromarray(np.ascontiguousarray(self.mesh.texture, dtype=np.uint8)).convert("RGB")
                self._texture_jpeg = _jpeg(image)
                preview = image.copy()
                preview.thumbnail((TEXTURE_PREVIEW_PX, TEXTURE_PREVIEW_PX), Image.BILINEAR)
                self._texture_preview_jpeg = _jpeg(preview)
            if self.model is not None and "model" not in self._side:
                self._side["model"] = self._encode_model()
            if self.preview is not None and "preview" not in self._side:
                self._side["preview"] = self._encode_preview()

    def _encode_mesh(self) -> tuple[dict, bytes]:
        header, blob = _encode_face_mesh(self.mesh)
        return {**header, "has_model": self.model is not None, "has_preview": self.preview is not None}, blob

    def _encode_model(self) -> tuple[dict, bytes, bytes | None]:
        """The model moved onto the scan (similarity fit of the shared landmark names), its landmarks."""
        from facereg.geometry import similarity_align

        model, model_landmarks = self.model
        scan_landmarks = self._history[0]
        common = [name for name in model_landmarks.names if name in scan_landmarks.names]
        source = model_landmarks.subset(common).positions if common else np.zeros((0, 3))
        target = scan_landmarks.subset(common).positions if common else np.zeros((0, 3))
        usable = np.isfinite(source).all(axis=1) & np.isfinite(target).all(axis=1)
        matrix, rms = np.eye(4), None
        if usable.sum() >= 3:
            fit = similarity_align(source[usable], target[usable])
            matrix, rms = fit.matrix, fit.rms_mm
        header, blob = _encode_face_mesh(model, matrix=matrix)
        rotation = matrix[:3, :3] / np.cbrt(np.linalg.det(matrix[:3, :3]))
        positions = model_landmarks.positions @ matrix[:3, :3].T + matrix[:3, 3]
        closest = model.closest_points(np.nan_to_num(model_landmarks.positions))
        normals = model.vertex_normals[model.kdtree.query(closest.points)[1]] @ rotation.T
        header.update({
            "landmark_names": list(model_landmarks.names),
            "landmark_positions": [p if np.isfinite(p).all() else None for p in np.round(positions, 4).tolist()],
            "landmark_normals": np.round(normals, 4).tolist(),
            "fit": {"shared_names": int(usable.sum()), "rms_mm": None if rms is None else round(rms, 3),
                    "scale": round(float(np.cbrt(np.linalg.det(matrix[:3, :3]))), 5)},
        })
        return header, blob, _side_jpeg(model.texture)

    def _encode_preview(self) -> tuple[dict, bytes, bytes | None]:
        """The preview GLB's base mesh (its own vertices: glTF has no seams) and morph displacements."""
        from facereg.export.gltf import unit_normals

        glb = self.preview
        normals = glb.normals if glb.normals is not None else unit_normals(glb.vertices, glb.faces)
        parts = [glb.vertices, normals] + ([glb.uv] if glb.uv is not None else [])
        blob = b"".join(np.ascontiguousarray(a, dtype="<f4").tobytes() for a in parts)
        blob += np.ascontiguousarray(glb.faces, dtype="<u4").tobytes()
        blob += np.ascontiguousarray(glb.displacements, dtype="<f4").tobytes()
        header = {"vertex_count": int(len(glb.vertices)), "index_count": int(glb.faces.size),
                  "has_uv": glb.uv is not None, "has_colors": False,
                  "has_texture": glb.texture is not None and glb.uv is not None,
                  "name": self.preview_name, "target_names": list(glb.target_names)}
        return header, blob, _side_jpeg(glb.texture) if header["has_texture"] else None

    def side_view(self, name: str) -> tuple[dict, bytes, bytes | None] | None:
        """(header, arrays, texture JPEG or None) of the side view `name` ('model', 'preview'), None
        when the session has none."""
        self.prepare()
        return self._side.get(name)

    def mesh_header(self) -> dict:
        self.prepare()
        return self._mesh_header

    def mesh_bytes(self) -> bytes:
        self.prepare()
        return self._mesh_bytes

    def texture_jpeg(self, *, preview: bool = False) -> bytes | None:
        """The texture as JPEG (None without one); `preview`: at most TEXTURE_PREVIEW_PX a side."""
        self.prepare()
        return self._texture_preview_jpeg if preview else self._texture_jpeg

    def landmarks_payload(self) -> dict:
        with self.lock:
            lm = self.landmarks
            confidence = lm.extras.get("confidence")
            placed = self.placed
            positions = [p if ok else None for p, ok in zip(np.round(lm.positions, 4).tolist(), placed)]
            return {
                "mode": self.mode,
                "names": list(lm.names),
                "positions": positions,
                "placed": placed.tolist(),
                "pinned": lm.pinned.tolist(),
                "confidence": None if confidence is None else np.round(confidence.astype(float), 3).tolist(),
                "can_rematch": self.rematch_function is not None,
                "rematch_hint": None if self.rematch_function is not None else
                "re-running needs the model: start with --model and --model-landmarks",
                "out_path": str(self.out_path),
                "dirty": self.dirty,
                "schematic": _schematic(lm.names),
                "can_undo": self._position > 0,
                "can_redo": self._position < len(self._history) - 1,
            }

    @property
    def placed(self) -> np.ndarray:
        """(k,) bool: landmarks with a position (all of them, except while marking)."""
        return np.isfinite(self.landmarks.positions).all(axis=1)

    # -- edits ------------------------------------------------------------------------------------
    def pick(self, origin, direction) -> dict:
        origin, direction = _as_vector(origin, "origin"), _as_vector(direction, "direction")
        if not np.linalg.norm(direction) > 0:
            raise RequestError("direction must not be zero")
        hits = self.mesh.cast_rays(origin[None], direction[None])
        if not hits.hit[0]:
            return {"hit": False}
        point = hits.points[0]
        vertex = int(self.mesh.kdtree.query(point)[1])
        return {"hit": True, "point": point.tolist(), "vertex": vertex}

    def visible(self, eye) -> dict:
        """Which landmarks a camera at `eye` (mm) sees: nothing of the surface in front of them.

        A landmark counts as seen when the first surface hit on the ray from `eye` towards it is
        within max(1.5 mm, 2 mean edges) of the landmark (it sits on the surface itself).
        """
        eye = _as_vector(eye, "eye")
        with self.lock:
            placed = self.placed
            positions = np.where(placed[:, None], self.landmarks.positions, eye + [0.0, 0.0, 1.0])
        offset = positions - eye
        distance = np.linalg.norm(offset, axis=1)
        hits = self.mesh.cast_rays(np.broadcast_to(eye, positions.shape), offset)
        tolerance = max(1.5, 2.0 * self.mesh.mean_edge_length)
        seen = placed & (~hits.hit | (hits.distance_mm >= distance - tolerance))
        return {"visible": seen.tolist()}

    def move(self, index, point) -> dict:
        point = _as_vector(point, "point")
        with self.lock:
            lm = self.landmarks
            index = _as_index(index, len(lm))
            closest = self.mesh.closest_points(point[None]).points[0]
            positions = lm.positions.copy()
            positions[index] = closest
            vertex_index = lm.vertex_index.copy()
            vertex_index[index] = int(self.mesh.kdtree.query(closest)[1])
            pinned = lm.pinned.copy()
            pinned[index] = self.mode == "correct"     # marking places points; pins mean nothing yet
            self._commit(replace(lm, positions=positions, vertex_index=vertex_index, pinned=pinned))
            return self.landmarks_payload()

    def _set_pinned(self, index, value: bool) -> dict:
        with self.lock:
            lm = self.landmarks
            index = _as_index(index, len(lm))
            if value and not self.placed[index]:
                raise RequestError(f"{lm.names[index]} is not placed yet; click the surface to place it")
            if lm.pinned[index] != value:
                pinned = lm.pinned.copy()
                pinned[index] = value
                self._commit(replace(lm, pinned=pinned))
            return self.landmarks_payload()

    def accept(self, index) -> dict:
        """Pin landmark `index` where it is (the matcher keeps it from now on)."""
        return self._set_pinned(index, True)

    def unpin(self, index) -> dict:
        return self._set_pinned(index, False)

    def rematch(self) -> dict:
        """Match again around the pinned landmarks; an unpinned one moves only where the matcher
        places it at a lower cost (its ``cost`` extra, eq. 1 plus the prior) than where it is.

        "Where it is" is scored by the re-run itself when the re-matching returns a
        ``previous_cost`` extra (:func:`facereg.viewer.session.rematch_function` does: the same
        terms and pins for both positions); else it is the current ``cost`` extra, from the
        earlier run. Without either on both sides (landmarks read from a .pp file, a matcher that
        does not report one) every unpinned landmark takes the new position. Pinned ones never move.
        """
        if self.rematch_function is None:
            raise RequestError("re-matching needs the model mesh and its landmarks (--model, --model-landmarks)")
        with self.lock:
            current = self.landmarks
            result = self.rematch_function(current)
            k = len(current)
            take = ~current.pinned
            extras_in = dict(result.extras)
            old_cost = extras_in.pop("previous_cost", current.extras.get("cost"))
            new_cost = extras_in.get("cost")
            compared = old_cost is not None and new_cost is not None and old_cost.shape == new_cost.shape == (k,)
            if compared:
                take &= new_cost < old_cost
            extras = {}
            for key, value in extras_in.items():
                mine = current.extras.get(key)
                if mine is not None and mine.shape == value.shape and len(value) == k:
                    extras[key] = np.where(take.reshape((k,) + (1,) * (value.ndim - 1)), value, mine)
                else:
                    extras[key] = value
            self._commit(replace(result, positions=np.where(take[:, None], result.positions, current.positions),
                                 vertex_index=np.where(take, result.vertex_index, current.vertex_index),
                                 pinned=current.pinned.copy(), extras=extras))
            moved = int((take & (np.linalg.norm(result.positions - current.positions, axis=1) > 1e-6)).sum())
            payload = self.landmarks_payload()
            payload["rematch"] = {"moved": moved, "kept": int((~current.pinned).sum()) - moved,
                                  "by_cost": bool(compared)}
            return payload

    # -- the template, while marking -----------------------------------------------------------------
    def _restructure(self, names: list[str], order: list[int | None]) -> dict:
        """New point list: names[j] takes the old point order[j] (None: a new, unplaced point)."""
        lm = self.landmarks
        k = len(names)
        positions = np.full((k, 3), np.nan)
        vertex_index = np.full(k, -1)
        for j, old in enumerate(order):
            if old is not None:
                positions[j], vertex_index[j] = lm.positions[old], lm.vertex_index[old]
        from facereg.schemes import SCHEMES

        scheme = next((name for name, s in SCHEMES.items() if s.names == tuple(names)), "custom")
        # Per-point extras (a matcher's costs) do not survive a new point list.
        self._commit(Landmarks(scheme, tuple(names), positions, vertex_index, np.zeros(k, dtype=bool)))
        return self.landmarks_payload()

    def _check_marking(self) -> None:
        if self.mode != "mark":
            raise RequestError("points can be added, renamed, deleted or reordered only while marking (facereg mark)")

    def _as_name(self, value, *, skip: int | None = None) -> str:
        if not isinstance(value, str) or not value.strip() or len(value) > 100 or any(c in value for c in "\r\n\t"):
            raise RequestError("a point name must be 1 to 100 characters on one line")
        name = value.strip()
        if any(n == name for i, n in enumerate(self.landmarks.names) if i != skip):
            raise RequestError(f"there is already a point called {name}")
        return name

    def add_point(self, name, after) -> dict:
        """A new unplaced point called `name` after point `after` (-1: first)."""
        with self.lock:
            self._check_marking()
            names = list(self.landmarks.names)
            if len(names) >= 1000:
                raise RequestError("at most 1000 points")
            name = self._as_name(name)
            after = -1 if after == -1 else _as_index(after, len(names))
            order: list[int | None] = list(range(len(names)))
            names.insert(after + 1, name)
            order.insert(after + 1, None)
            return self._restructure(names, order)

    def rename_point(self, index, name) -> dict:
        with self.lock:
            self._check_marking()
            index = _as_index(index, len(self.landmarks))
            names = list(self.landmarks.names)
            names[index] = self._as_name(name, skip=index)
            return self._restructure(names, list(range(len(names))))

    def delete_point(self, index) -> dict:
        with self.lock:
            self._check_marking()
            index = _as_index(index, len(self.landmarks))
            if len(self.landmarks) == 1:
                raise RequestError("the last point cannot be deleted")
            order = [i for i in range(len(self.landmarks)) if i != index]
            return self._restructure([self.landmarks.names[i] for i in order], order)

    def move_point(self, index, to) -> dict:
        """Reorder: point `index` goes to position `to` in the list."""
        with self.lock:
            self._check_marking()
            k = len(self.landmarks)
            index, to = _as_index(index, k), _as_index(to, k)
            order = list(range(k))
            order.insert(to, order.pop(index))
            return self._restructure([self.landmarks.names[i] for i in order], order)

    def undo(self) -> dict:
        with self.lock:
            if self._position == 0:
                raise RequestError("nothing to undo")
            self._position -= 1
            return self.landmarks_payload()

    def redo(self) -> dict:
        with self.lock:
            if self._position >= len(self._history) - 1:
                raise RequestError("nothing to redo")
            self._position += 1
            return self.landmarks_payload()

    def save(self) -> dict:
        with self.lock:
            missing = [name for name, ok in zip(self.landmarks.names, self.placed) if not ok]
            if missing:
                raise RequestError(f"{len(missing)} of {len(self.placed)} points are not placed yet (next: "
                                   f"{missing[0]}); place them before saving")
            suffix = self.out_path.suffix.lower()
            unit = self.mesh.source_unit if suffix in (".pp", ".ljson") else "mm"
            try:
                write_landmarks(self.out_path, self.landmarks, unit=unit, mesh_name=Path(self.mesh.name).name)
            except OSError as exc:
                raise RequestError(f"{self.out_path}: cannot write ({exc.strerror or exc}); nothing was "
                                   f"saved") from None
            self._saved = self.landmarks
            return {"path": str(self.out_path), **self.landmarks_payload()}


def _schematic(names) -> list | None:
    """Where each named point sits on a schematic frontal face ([x, y] mm, x to the subject's left;
    None for names outside iBUG-68), or None when no name is an iBUG-68 one: the reference picture."""
    from facereg.schemes import SCHEMES, schematic_ibug68_mm

    ibug = {name: i for i, name in enumerate(SCHEMES["ibug68"].names)}
    if not any(name in ibug for name in names):
        return None
    points = np.round(schematic_ibug68_mm(), 1).tolist()
    return [points[ibug[name]] if name in ibug else None for name in names]


def _encode_face_mesh(mesh: FaceMesh, *, matrix: np.ndarray | None = None) -> tuple[dict, bytes]:
    """(header, little-endian arrays) of `mesh` for the page, split at UV seams; `matrix` (4, 4)
    moves it (a similarity: normals are rotated)."""
    if mesh.uv is not None and mesh.face_uv is not None:
        faces, source_vertex, source_uv = split_uv_seams(mesh.faces, mesh.face_uv)
        uv = mesh.uv[source_uv]
    else:
        faces, source_vertex, uv = mesh.faces, np.arange(mesh.vertex_count), None
    colors = None
    if mesh.texture is None and mesh.vertex_rgb is not None:
        colors = mesh.vertex_rgb[source_vertex]
    vertices, normals = mesh.vertices[source_vertex], mesh.vertex_normals[source_vertex]
    if matrix is not None:
        vertices = vertices @ matrix[:3, :3].T + matrix[:3, 3]
        normals = normals @ (matrix[:3, :3] / np.cbrt(np.linalg.det(matrix[:3, :3]))).T
    parts = [vertices, normals] + [a for a in (uv, colors) if a is not None]
    blob = b"".join(np.ascontiguousarray(a, dtype="<f4").tobytes() for a in parts)
    blob += np.ascontiguousarray(faces, dtype="<u4").tobytes()
    header = {"vertex_count": int(len(source_vertex)), "index_count": int(faces.size),
              "has_uv": uv is not None, "has_colors": colors is not None,
              "has_texture": mesh.texture is not None and uv is not None, "name": Path(mesh.name).name}
    return header, blob


def _side_jpeg(texture: np.ndarray | None) -> bytes | None:
    """A side view's texture as JPEG, at most 2 x TEXTURE_PREVIEW_PX a side (None without one)."""
    if texture is None:
        return None
    image = Image.fromarray(np.ascontiguousarray(texture, dtype=np.uint8)).convert("RGB")
    image.thumbnail((2 * TEXTURE_PREVIEW_PX, 2 * TEXTURE_PREVIEW_PX), Image.BILINEAR)
    return _jpeg(image)


def _jpeg(image: Image.Image) -> bytes:
    buffer = io.BytesIO()
    image.save(buffer, format="JPEG", quality=TEXTURE_JPEG_QUALITY)
    return buffer.getvalue()


def _static(name: str) -> bytes:
    return resources.files("facereg.viewer").joinpath("static", name).read_bytes()


def _reject_constant(name: str):
    raise RequestError(f"{name} is not allowed; send finite numbers")


def _security_headers() -> dict[str, str]:
    return {
        "Cache-Control": "no-store",
        "X-Content-Type-Options": "nosniff",
        "X-Frame-Options": "DENY",
        "Referrer-Policy": "no-referrer",
        "Cross-Origin-Resource-Policy": "same-origin",
        "Content-Security-Policy": "default-src 'none'; script-src 'self'; style-src 'self' 'unsafe-inline'; "
                                   "img-src 'self' blob:; connect-src 'self'; frame-ancestors 'none'; "
                                   "base-uri 'none'; form-action 'none'",
    }


class _Refused(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def make_handler():
    """The request handler class; it finds the session, token and port on its server.

    (No closure over the session: a class sits in a reference cycle, which would keep the mesh and
    its native search structures alive until interpreter exit.)
    """

    class Handler(BaseHTTPRequestHandler):
        server_version = "facereg-correct"
        sys_version = ""
        timeout = SOCKET_TIMEOUT_S

        def setup(self):
            super().setup()
            # Hang up on a client that has not sent its whole request in time (slow-loris), so it
            # cannot hold this thread; cancelled once the request is in.
            self._deadline = threading.Timer(REQUEST_DEADLINE_S, self._hang_up)
            self._deadline.daemon = True
            self._deadline.start()

        def _hang_up(self):
            try:
                self.connection.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

        def finish(self):
            self._deadline.cancel()
            try:
                super().finish()
            except _CLIENT_GONE:
                pass

        def handle(self):
            try:
                super().handle()
            except _CLIENT_GONE:
                pass   # the tab was closed mid-transfer: nothing to report

        def log_message(self, format, *args):   # keep the terminal quiet; errors are sent as JSON
            return

        # -- responses ------------------------------------------------------------------------
        def _send(self, status: int, body: bytes, content_type: str, headers: dict | None = None) -> None:
            self.send_response(status)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            for key, value in {**_security_headers(), **(headers or {})}.items():
                self.send_header(key, value)
            self.end_headers()
            if self.command != "HEAD":
                self.wfile.write(body)

        def _json(self, payload, status: int = 200) -> None:
            if isinstance(payload, dict) and "names" in payload and self.server.batch is not None:
                payload = {**payload, "batch": self.server.batch.status()}   # every landmarks reply
            self._send(status, json.dumps(payload, allow_nan=False).encode(), "application/json")

        # -- checks -----------------------------------------------------------------------------
        def _check_host(self) -> None:
            port = self.server.server_address[1]
            if self.headers.get("Host", "").lower() not in (f"127.0.0.1:{port}", f"localhost:{port}"):
                raise _Refused(HTTPStatus.MISDIRECTED_REQUEST,
                               f"this server answers only to 127.0.0.1:{port} and localhost:{port}")

        def _cookie_token(self) -> str | None:
            try:
                cookie = SimpleCookie(self.headers.get("Cookie", ""))
            except CookieError:
                return None
            morsel = cookie.get(self.server.cookie_name)
            return None if morsel is None else morsel.value

        def _valid(self, token: str | None) -> bool:
            return token is not None and hmac.compare_digest(token.encode(), self.server.token.encode())

        def _check_origin(self) -> None:
            port = self.server.server_address[1]
            origin = self.headers.get("Origin")
            if origin is None:
                if self.headers.get("Sec-Fetch-Site") != "same-origin":
                    raise _Refused(HTTPStatus.FORBIDDEN, "a POST needs an Origin header of this server")
            elif origin.lower() not in (f"http://127.0.0.1:{port}", f"http://localhost:{port}"):
                raise _Refused(HTTPStatus.FORBIDDEN, f"requests from {origin[:80]} are not allowed")

        def _read_json_body(self) -> dict:
            content_type = self.headers.get("Content-Type", "").split(";")[0].strip().lower()
            if content_type != "application/json":
                raise _Refused(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "send the request body as application/json")
            if "chunked" in self.headers.get("Transfer-Encoding", "").lower():
                raise _Refused(HTTPStatus.LENGTH_REQUIRED, "send a Content-Length, not a chunked body")
            raw = self.headers.get("Content-Length")
            if raw is None:
                raise _Refused(HTTPStatus.LENGTH_REQUIRED, "a POST needs a Content-Length")
            if not raw.strip().isdigit():
                raise _Refused(HTTPStatus.BAD_REQUEST, f"bad Content-Length {raw[:40]!r}")
            length = int(raw)
            if length > MAX_BODY_BYTES:
                raise _Refused(HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                               f"request body of {length} bytes; the limit is {MAX_BODY_BYTES}")
            body = self.rfile.read(length)
            if len(body) != length:
                raise _Refused(HTTPStatus.BAD_REQUEST, "request body shorter than its Content-Length")
            self._deadline.cancel()
            try:
                value = json.loads(body or b"{}", parse_constant=_reject_constant)
            except RequestError as exc:
                raise _Refused(HTTPStatus.BAD_REQUEST, str(exc)) from None
            except (ValueError, RecursionError) as exc:   # JSONDecodeError, bad UTF-8, too deep
                raise _Refused(HTTPStatus.BAD_REQUEST, f"body is not valid JSON ({exc.__class__.__name__})") from None
            if not isinstance(value, dict):
                raise _Refused(HTTPStatus.BAD_REQUEST, "body must be a JSON object")
            return value

        def _guarded(self, method: str) -> None:
            try:
                self._check_host()
                url = urlsplit(self.path)
                query = parse_qs(url.query)
                query_token = query.get("token", [None])[0]
                if method == "GET" and url.path == "/" and self._valid(query_token):
                    # First load: trade the URL token for a cookie and drop it from the address bar.
                    self._send(HTTPStatus.SEE_OTHER, b"", "text/plain", {
                        "Location": url.path or "/",
                        "Set-Cookie": f"{self.server.cookie_name}={self.server.token}; Path=/; HttpOnly; "
                                      f"SameSite=Strict"})
                    return
                if not (self._valid(self._cookie_token()) or self._valid(query_token)):
                    raise _Refused(HTTPStatus.FORBIDDEN,
                                   "missing or wrong token: open the URL that `facereg correct` (or `mark`) printed")
                if method == "GET":
                    self._deadline.cancel()
                    self._get(url.path)
                else:
                    self._check_origin()
                    self._post(url.path, self._read_json_body())
            except _Refused as exc:
                self.close_connection = True
                self._json({"error": str(exc)}, exc.status)
            except FaceRegError as exc:
                self._json({"error": str(exc)}, HTTPStatus.BAD_REQUEST)
            except _CLIENT_GONE:
                raise
            except Exception as exc:
                # A bug: the terminal gets the traceback, the page a message, and the server goes on.
                traceback.print_exc(file=sys.stderr)
                self._json({"error": f"internal error ({exc.__class__.__name__}); see the terminal"},
                           HTTPStatus.INTERNAL_SERVER_ERROR)

        def do_GET(self):
            self._guarded("GET")

        def do_HEAD(self):
            self._guarded("GET")

        def do_POST(self):
            self._guarded("POST")

        # -- routes -----------------------------------------------------------------------------
        def _get(self, path: str) -> None:
            session = self.server.session
            if path == "/":
                self._send(200, _static("index.html"), "text/html; charset=utf-8")
            elif path == "/viewer.js":
                self._send(200, _static("viewer.js"), "text/javascript; charset=utf-8")
            elif path == "/api/mesh":
                self._json(session.mesh_header())
            elif path == "/api/mesh.bin":
                self._send(200, session.mesh_bytes(), "application/octet-stream")
            elif path == "/api/landmarks":
                self._json(session.landmarks_payload())
            elif path in ("/api/texture.jpg", "/api/texture-preview.jpg"):
                jpeg = session.texture_jpeg(preview=path == "/api/texture-preview.jpg")
                if jpeg is None:
                    self._json({"error": "this mesh has no texture"}, HTTPStatus.NOT_FOUND)
                else:
                    self._send(200, jpeg, "image/jpeg")
            elif path in _SIDE_ROUTES:
                name, part = _SIDE_ROUTES[path]
                view = session.side_view(name)
                if view is None or (part == "texture" and view[2] is None):
                    what = {"model": "no model (start with --model and --model-landmarks)",
                            "preview": "no preview (start with --preview REG.glb)"}[name]
                    self._json({"error": f"this session has {what}" if view is None else f"the {name} has no texture"},
                               HTTPStatus.NOT_FOUND)
                elif part == "header":
                    self._json(view[0])
                elif part == "arrays":
                    self._send(200, view[1], "application/octet-stream")
                else:
                    self._send(200, view[2], "image/jpeg")
            else:
                self._json({"error": f"no such page {path[:80]}"}, HTTPStatus.NOT_FOUND)

        def _post(self, path: str, body: dict) -> None:
            session = self.server.session
            fields = {"/api/pick": ("origin", "direction"), "/api/visible": ("eye",), "/api/move": ("index", "point"),
                      "/api/accept": ("index",), "/api/unpin": ("index",), "/api/quit": ("save",), "/api/next": ("save",),
                      "/api/add": ("name", "after"), "/api/rename": ("index", "name"), "/api/delete": ("index",),
                      "/api/reorder": ("index", "to"),
                      "/api/rematch": (), "/api/undo": (), "/api/redo": (), "/api/save": ()}
            if path not in fields:
                raise _Refused(HTTPStatus.NOT_FOUND, f"no such action {path[:80]}")
            expected = fields[path]
            if set(body) - set(expected):
                raise RequestError(f"unexpected fields {sorted(body)[:5]}; {path} takes {list(expected)}")
            missing = [key for key in expected if key not in body]
            if missing:
                raise RequestError(f"{path} needs {', '.join(missing)}")
            if path == "/api/pick":
                self._json(session.pick(body["origin"], body["direction"]))
            elif path == "/api/visible":
                self._json(session.visible(body["eye"]))
            elif path == "/api/move":
                self._json(session.move(body["index"], body["point"]))
            elif path in ("/api/accept", "/api/unpin"):
                self._json(getattr(session, path.rsplit("/", 1)[1])(body["index"]))
            elif path == "/api/add":
                self._json(session.add_point(body["name"], body["after"]))
            elif path == "/api/rename":
                self._json(session.rename_point(body["index"], body["name"]))
            elif path == "/api/delete":
                self._json(session.delete_point(body["index"]))
            elif path == "/api/reorder":
                self._json(session.move_point(body["index"], body["to"]))
            elif path == "/api/next":
                if self.server.batch is None:
                    raise RequestError("not a batch review: there is no next scan")
                if not isinstance(body["save"], bool):
                    raise RequestError("save must be true or false")
                saved = session.save()["path"] if body["save"] else None
                following = self.server.batch.advance()
                if following is None:
                    self._json({"done": True, "saved": saved})
                    self.server.request_stop(saved=saved)
                else:
                    following.prepare()
                    self.server.session = following
                    self._json({"done": False, "saved": saved, "batch": self.server.batch.status()})
            elif path == "/api/quit":
                if not isinstance(body["save"], bool):
                    raise RequestError("save must be true or false")
                saved = session.save()["path"] if body["save"] else None
                self._json({"stopped": True, "saved": saved, "dirty": session.dirty})
                self.server.request_stop(saved=saved)
            else:
                self._json(getattr(session, path.rsplit("/", 1)[1])())

    return Handler


class CorrectionServer(ThreadingHTTPServer):
    """The correction tool's server on 127.0.0.1; `url` (with the token) is what the user opens."""

    daemon_threads = True

    def __init__(self, session: CorrectionSession, *, port: int = 0, token: str | None = None, batch=None):
        self.session = session
        self.batch = batch          # a facereg.viewer.batch.Batch: /api/next moves to its next scan
        self.token = token or secrets.token_urlsafe(24)
        self.stopped_by_page = threading.Event()
        self.saved_on_quit: str | None = None
        super().__init__(("127.0.0.1", port), make_handler())
        # Cookies ignore ports: one name per port keeps two sessions on the same host apart.
        self.cookie_name = f"facereg_token_{self.server_address[1]}"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}/?token={self.token}"

    def request_stop(self, *, saved: str | None = None) -> None:
        """Stop serve_forever() from a request thread (it cannot call shutdown() on itself)."""
        self.saved_on_quit = saved
        self.stopped_by_page.set()
        threading.Thread(target=self.shutdown, daemon=True).start()

    def handle_error(self, request, client_address):
        if isinstance(sys.exc_info()[1], _CLIENT_GONE):
            return
        super().handle_error(request, client_address)


def serve(session: CorrectionSession, *, port: int = 0, token: str | None = None, batch=None) -> CorrectionServer:
    """A server for `session` on 127.0.0.1 (port 0 = any free port); call serve_forever() on it.

    The mesh and texture are encoded before the socket is bound, so the page loads at once.
    """
    if not 0 <= port <= 65535:
        raise FaceRegError(f"--port {port} is not a port number; use 0 (any free port) to 65535")
    session.prepare()
    try:
        return CorrectionServer(session, port=port, token=token, batch=batch)
    except OSError as exc:
        raise FaceRegError(f"cannot listen on 127.0.0.1:{port} ({exc.strerror}); pass another --port "
                           f"or 0") from None
