"""glTF export: round trip, Khronos validator, and three.js in headless Chromium."""

from __future__ import annotations

import http.server
import json
import os
import shutil
import subprocess
import threading
import urllib.parse
from pathlib import Path

import numpy as np
import pytest
import trimesh

from facereg.errors import InputFileError
from facereg.export import read_glb_morphs, split_uv_seams, write_glb, write_obj_sequence

BROWSER_DIR = Path(__file__).parent / "browser"
CHROMIUM = Path(os.environ.get("FACEREG_CHROMIUM", "/usr/bin/chromium"))
INSTALL_HINT = "run tools/install_browser_deps.sh"


def _node_modules() -> Path:
    cache = Path(os.environ.get("FACEREG_CACHE", Path.home() / ".cache" / "facereg"))
    return Path(os.environ.get("FACEREG_NODE_DIR", cache / "node")) / "node_modules"


def _need_node_package(name: str) -> Path:
    if shutil.which("node") is None:
        pytest.skip(f"needs node on PATH: {INSTALL_HINT}")
    package = _node_modules() / name
    if not package.is_dir():
        pytest.skip(f"needs npm package {name} in {_node_modules()}: {INSTALL_HINT}")
    return package


def _node(script: str, *args: str, timeout: float = 120) -> list[dict]:
    env = dict(os.environ, NODE_PATH=str(_node_modules()))
    run = subprocess.run(["node", str(BROWSER_DIR / script), *args], capture_output=True, text=True,
                         env=env, timeout=timeout)
    assert run.returncode == 0, run.stderr
    return [json.loads(line) for line in run.stdout.splitlines() if line.strip()]


def validate(path: Path) -> dict:
    _need_node_package("gltf-validator")
    return _node("validate.cjs", str(path))[0]


# ---- fixtures ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def face():
    """A face-sized textured half-sphere (mm) with a UV seam, two expressions and an animation."""
    sphere = trimesh.creation.uv_sphere(radius=80.0, count=[24, 32])   # has duplicate seam-free poles
    vertices = np.asarray(sphere.vertices, dtype=np.float64)
    faces = np.asarray(sphere.faces, dtype=np.int64)
    keep = vertices[faces].mean(axis=1)[:, 2] > 0                         # front half, like a scan
    faces = faces[keep]
    used = np.unique(faces)
    remap = np.full(len(vertices), -1)
    remap[used] = np.arange(len(used))
    vertices, faces = vertices[used], remap[faces]
    uv = np.column_stack([vertices[:, 0] / 160 + 0.5, vertices[:, 1] / 160 + 0.5])
    rng = np.random.default_rng(6)
    texture = rng.integers(0, 256, size=(48, 40, 3), dtype=np.uint8)     # not a power of two
    n = len(vertices)
    joy = np.column_stack([0.15 * vertices[:, 0], np.zeros(n), np.zeros(n)])
    surprise = np.column_stack([np.zeros(n), 0.1 * np.maximum(vertices[:, 1], 0), np.zeros(n)])
    times = np.array([0.0, 0.4, 0.8, 1.2])
    weights = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    return dict(vertices=vertices, faces=faces, uv=uv, texture=texture,
                morph_targets={"joy": joy, "surprise": surprise}, animation=(times, weights))


# ---- round trip ----------------------------------------------------------------------------------
def test_round_trip_recovers_arrays_in_mm(face, tmp_path):
    path = tmp_path / "face.glb"
    info = write_glb(path, **face, name="sphere")
    back = read_glb_morphs(path)
    assert info.vertex_count == len(face["vertices"]) and info.target_names == ["joy", "surprise"]
    assert np.allclose(back.vertices, face["vertices"], atol=1e-3)          # float32 metres -> < 1 um error
    assert np.array_equal(back.faces, face["faces"])
    assert back.target_names == ["joy", "surprise"]
    assert np.allclose(back.displacements[0], face["morph_targets"]["joy"], atol=1e-3)
    assert np.allclose(back.displacements[1], face["morph_targets"]["surprise"], atol=1e-3)
    assert np.allclose(back.times_s, face["animation"][0]) and np.allclose(back.weights, face["animation"][1])
    assert np.allclose(back.uv, face["uv"], atol=1e-6)
    assert np.array_equal(back.texture, face["texture"])
    assert np.allclose(np.linalg.norm(back.normals, axis=1), 1.0, atol=1e-5)
    # Stored in metres, as glTF requires: a 160 mm face spans 0.16 m.
    span_m = np.ptp(back.vertices, axis=0) / 1000.0
    assert 0.15 < span_m[0] < 0.17


def test_per_corner_uv_splits_seam_vertices(tmp_path):
    # Two triangles sharing an edge whose second corner has different UVs on each side.
    vertices = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], dtype=float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]])
    face_uv = np.array([[0, 1, 2], [0, 4, 3]])                  # vertex 2 has uv 2 and uv 4
    new_faces, source_vertex, source_uv = split_uv_seams(faces, face_uv)
    assert len(source_vertex) == 5
    assert np.array_equal(source_vertex[new_faces], faces)       # same corners, same positions
    assert np.array_equal(source_uv[new_faces], face_uv)
    lift = {"lift": np.tile([0.0, 0.0, 5.0], (4, 1))}
    info = write_glb(tmp_path / "quad.glb", vertices=vertices, faces=faces, uv=uv, face_uv=face_uv,
                     texture=np.zeros((4, 4, 3), np.uint8), morph_targets=lift)
    back = read_glb_morphs(info.path)
    assert np.allclose(back.vertices, vertices[info.source_vertex], atol=1e-4)
    assert np.allclose(back.uv[back.faces], uv[face_uv], atol=1e-6)
    assert np.allclose(back.displacements[0][:, 2], 5.0, atol=1e-4)


def test_bad_inputs(face, tmp_path):
    with pytest.raises(ValueError, match="strictly increasing"):
        write_glb(tmp_path / "a.glb", vertices=face["vertices"], faces=face["faces"],
                  morph_targets=face["morph_targets"], animation=([0.0, 0.0], [[0, 0], [1, 1]]))
    with pytest.raises(ValueError, match="rows"):
        write_glb(tmp_path / "a.glb", vertices=face["vertices"], faces=face["faces"],
                  morph_targets={"bad": np.zeros((3, 3))})
    (tmp_path / "junk.glb").write_bytes(b"not a glb at all")
    with pytest.raises(InputFileError):
        read_glb_morphs(tmp_path / "junk.glb")
    assert [p.name for p in tmp_path.iterdir()] == ["junk.glb"], "failed writes must leave no temporary files"


def test_obj_sequence_writes_frames_readable_by_trimesh(face, tmp_path):
    joy = face["morph_targets"]["joy"]
    frames = face["vertices"][None] + np.linspace(0, 1, 3)[:, None, None] * joy[None]
    paths = write_obj_sequence(tmp_path / "seq", frames, face["faces"], uv=face["uv"], texture=face["texture"])
    assert [p.name for p in paths] == ["frame_0000.obj", "frame_0001.obj", "frame_0002.obj"]
    assert (tmp_path / "seq" / "face.mtl").exists() and (tmp_path / "seq" / "face.png").exists()
    last = trimesh.load(paths[-1], process=False, maintain_order=True)
    assert np.allclose(last.vertices, frames[-1], atol=1e-4)
    assert np.array_equal(last.faces, face["faces"])


# ---- Khronos validator -------------------------------------------------------------------------------
@pytest.mark.parametrize("variant", ["textured", "vertex_colors", "plain", "seams"])
def test_khronos_validator_reports_no_errors(face, tmp_path, variant):
    path = tmp_path / f"{variant}.glb"
    kwargs = dict(face)
    if variant == "vertex_colors":
        kwargs.pop("texture")
        kwargs["uv"] = None
        kwargs["vertex_colors"] = np.full((len(face["vertices"]), 3), [200, 150, 120], np.uint8)
    elif variant == "plain":
        kwargs = dict(vertices=face["vertices"], faces=face["faces"])
    elif variant == "seams":
        # per-corner UVs: each face gets its own three UV rows
        corner_uv = face["uv"][face["faces"]].reshape(-1, 2)
        kwargs.update(uv=corner_uv, face_uv=np.arange(corner_uv.shape[0]).reshape(-1, 3), morph_normals=False)
    write_glb(path, **kwargs)
    report = validate(path)
    assert report["errors"] == 0, report["messages"]
    assert report["warnings"] == 0, report["messages"]
    if variant != "plain":
        assert report["info"]["hasMorphTargets"] is True
        assert report["info"]["animationCount"] == 1


# ---- three.js in headless Chromium ------------------------------------------------------------------------
class _Handler(http.server.SimpleHTTPRequestHandler):
    """Serves /three/ from node_modules/three, /harness/ from tests/export/browser, /data/ from a folder."""

    roots: dict[str, Path] = {}

    def translate_path(self, path):
        path = urllib.parse.unquote(urllib.parse.urlsplit(path).path)
        for prefix, root in self.roots.items():
            if path.startswith(prefix):
                relative = Path(path[len(prefix):])
                if ".." in relative.parts:
                    break
                return str(root / relative)
        return str(Path("/nonexistent"))

    def log_message(self, *args):   # keep pytest output clean
        pass


@pytest.fixture
def http_root(tmp_path):
    three = _need_node_package("three")
    _need_node_package("playwright-core")
    if not CHROMIUM.exists():
        pytest.skip(f"needs Debian chromium at {CHROMIUM}: {INSTALL_HINT}")
    handler = type("Handler", (_Handler,), {"roots": {"/three/": three, "/harness/": BROWSER_DIR,
                                                      "/data/": tmp_path}})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", tmp_path
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.browser
def test_threejs_loads_morphs_and_animation_changes_weights(face, http_root):
    base_url, folder = http_root
    write_glb(folder / "face.glb", **face)
    url = f"{base_url}/harness/morph_page.html?glb=/data/face.glb&seconds=1.5"
    result = _node("run_three.cjs", url, str(CHROMIUM))[0]
    assert result["ok"], result["errors"] + result["console"]
    assert result["morphTargetCount"] == 2
    assert result["morphAttributeCount"] == 2
    assert result["morphTargetNames"] == ["joy", "surprise"]
    assert result["animationCount"] == 1 and result["hasTexture"]
    assert result["vertexCount"] == len(face["vertices"])
    samples = result["samples"]
    assert len(samples) >= 5
    weights = np.array([s["weights"] for s in samples])
    assert np.ptp(weights[:, 0]) > 0.3 and np.ptp(weights[:, 1]) > 0.3, "weights must change over time"
    # three.js interpolates LINEARly, as written: compare with numpy at the times the mixer reported.
    times_s, keys = face["animation"]
    played = np.array([s["time"] for s in samples])
    expected = np.column_stack([np.interp(played, times_s, keys[:, j]) for j in range(keys.shape[1])])
    assert np.allclose(weights, expected, atol=1e-3)


# ---- unit normals at degenerate triangles ------------------------------------------------------------
def _collapsed(face):
    """The face with a 2-ring patch collapsed to one point (zero-area triangles, as a registration
    leaves over a scan hole) and one vertex that no triangle uses."""
    vertices, faces = face["vertices"].copy(), face["faces"]
    centre = int(np.argmax(vertices[:, 2]))
    ring = np.unique(faces[np.isin(faces, [centre]).any(axis=1)])
    ring2 = np.unique(faces[np.isin(faces, ring).any(axis=1)])
    vertices[ring2] = vertices[centre]
    vertices = np.vstack([vertices, [[0.0, 0.0, 200.0]]])
    return vertices, faces, ring2


def test_normals_are_unit_at_collapsed_triangles_and_unused_vertices(face, tmp_path):
    from facereg import geometry
    from facereg.export.gltf import unit_normals

    vertices, faces, _ = _collapsed(face)
    zero = np.linalg.norm(geometry.vertex_normals(vertices, faces), axis=1) == 0
    assert zero.sum() > 50 and zero[-1]                  # what made the validator fail before
    normals = unit_normals(vertices, faces)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    # the collapsed patch (at the sphere's front pole) takes its neighbours' direction, about +z
    assert (normals[zero[:-1].nonzero()[0], 2] > 0.9).all()
    n = len(vertices)
    lift = np.zeros((n, 3))
    lift[:, 2] = 0.05 * vertices[:, 1]
    path = tmp_path / "holes.glb"
    write_glb(path, vertices=vertices, faces=faces, morph_targets={"lift": lift},
              animation=([0.0, 1.0], [[0.0], [1.0]]))
    back = read_glb_morphs(path)
    assert np.allclose(np.linalg.norm(back.normals, axis=1), 1.0, atol=1e-5)
    report = validate(path)
    assert report["errors"] == 0, report["messages"]


def test_morph_normals_are_the_deformed_faces_normals(face, tmp_path):
    from facereg.export.gltf import unit_normals

    import pygltflib

    bend = np.zeros_like(face["vertices"])
    bend[:, 2] = 0.004 * face["vertices"][:, 0] ** 2
    path = tmp_path / "bend.glb"
    info = write_glb(path, vertices=face["vertices"], faces=face["faces"], morph_targets={"bend": bend})
    gltf = pygltflib.GLTF2().load(str(path))
    blob = gltf.binary_blob()
    accessor = gltf.accessors[gltf.meshes[0].primitives[0].targets[0]["NORMAL"]]
    view = gltf.bufferViews[accessor.bufferView]
    delta = np.frombuffer(blob[view.byteOffset:view.byteOffset + view.byteLength], np.float32).reshape(-1, 3)
    back = read_glb_morphs(path)
    expected = unit_normals(face["vertices"] + bend, face["faces"])[info.source_vertex]
    assert np.allclose(back.normals + delta, expected, atol=1e-5)
    assert np.abs(delta).max() > 0.2   # the bend really turns the normals
