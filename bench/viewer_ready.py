"""Correction tool start-up benchmark: time from `facereg correct`'s first line to a usable page.

Scan: james.obj (menpo3d sample) midpoint-subdivided twice (~100k vertices, ~200k triangles) with
its texture upscaled to 4096 x 4096 (a 4+ MB PNG beside the OBJ): the size of a real studio scan.
It is made once in $FACEREG_CACHE/bench/viewer.

Figures, one run:
  - ready_s: headless Chromium (launched beforehand) opens the printed URL; time until the page sets
    its "ready" marker (mesh, landmarks and a 1024 px preview texture on the GPU, first draw issued,
    every control live; the page's own clock), measured from the moment the CLI's first line arrives;
  - first_frame_s: the same until that first frame is on screen (two animation frames later); with
    no GPU, Chromium rasterises WebGL in software (SwiftShader), which dominates this figure;
  - with_model: the same with --model template.ply --model-landmarks template.ljson (the review's
    side view): ready_s (the scan's view usable) and side_s (the model beside it, fitted and drawn);
  - texture: bytes and encode time of what the page fetches now (JPEG, encoded once before the
    server listens) against the peer, the previous server's PNG re-encoded on every request;
  - mesh: bytes of the binary mesh payload against the previous JSON payload.

    PYTHONPATH=src python bench/viewer_ready.py [--runs 3]

Writes bench/results/viewer_ready.json. Needs node, /usr/bin/chromium and playwright-core
(tools/install_browser_deps.sh).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

from facereg.geometry import unique_edges
from facereg.io import load_mesh, save_mesh
from facereg.io.image import png_bytes
from facereg.mesh import FaceMesh
from facereg.paths import cache_dir, shared_dir

HERE = Path(__file__).resolve().parent
REPO = HERE.parent


def _midpoint(faces: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One 1-to-4 midpoint split of (faces, per-index values): new faces, values with edge midpoints."""
    edges = unique_edges(faces)
    key = {tuple(e): len(values) + i for i, e in enumerate(map(tuple, edges))}
    mid = np.array([[key[tuple(sorted((f[a], f[b])))] for a, b in ((0, 1), (1, 2), (2, 0))] for f in faces])
    values = np.concatenate([values, (values[edges[:, 0]] + values[edges[:, 1]]) / 2])
    a, b, c = faces.T
    ab, bc, ca = mid.T
    return np.concatenate([np.stack(t, 1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))]), values


def big_scan(folder: Path) -> tuple[Path, Path]:
    """(OBJ, landmarks) of the ~100k-vertex textured james, made once."""
    obj = folder / "james_x16.obj"
    landmarks = shared_dir() / "data" / "menpo3d-sample" / "james.ljson"
    if obj.exists():
        return obj, landmarks
    folder.mkdir(parents=True, exist_ok=True)
    mesh = load_mesh(shared_dir() / "data" / "menpo3d-sample" / "james.obj")
    faces, vertices, face_uv, uv = mesh.faces, mesh.vertices, mesh.face_uv, mesh.uv
    for _ in range(2):
        new_faces, vertices = _midpoint(faces, vertices)
        face_uv, uv = _midpoint(face_uv, uv)
        faces = new_faces
    texture = np.asarray(Image.fromarray(mesh.texture).resize((4096, 4096), Image.BICUBIC))
    save_mesh(obj, FaceMesh(vertices, faces, uv=uv, face_uv=face_uv, texture=texture, name=str(obj)))
    return obj, landmarks


def ready_time(obj: Path, landmarks: Path, out: Path, node_modules: Path, *, model: bool = False) -> dict:
    """One start: Chromium up first, then the CLI; seconds from its first line to the page's ready
    (`model`: with the template as the model, shown beside the scan)."""
    env = {**os.environ, "NODE_PATH": str(node_modules), "PYTHONPATH": str(REPO / "src")}
    sample = shared_dir() / "data" / "menpo3d-sample"
    model_options = ["--model", str(sample / "template.ply"), "--model-landmarks", str(sample / "template.ljson")] if model else []
    node = subprocess.Popen(["node", str(HERE / "viewer_ready.cjs")], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=env)
    assert node.stdout.readline().strip() == "browser-up"
    cli = subprocess.Popen([str(Path(sys.executable).with_name("facereg")), "correct", str(obj), str(landmarks), "-o", str(out),
                            "--no-browser", *model_options], stdin=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        started = time.perf_counter()
        line = cli.stderr.readline()
        first_line_s = time.perf_counter() - started
        url = line.split(" at ", 1)[1].split()[0]
        node.stdin.write(url + "\n")
        node.stdin.close()
        result = json.loads(node.stdout.readline())
        node.wait(timeout=60)
        cli.stdin.write("q\n")        # not dirty: q stops it without asking
        cli.stdin.close()
        cli.wait(timeout=30)
    finally:
        for process in (node, cli):
            if process.poll() is None:
                process.kill()
                process.wait()
    return {"cli_first_line_s": first_line_s, **result}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args()
    node_modules = Path(os.environ.get("FACEREG_NODE_DIR", cache_dir() / "node")) / "node_modules"
    chromium = Path(os.environ.get("FACEREG_CHROMIUM", "/usr/bin/chromium"))
    if shutil.which("node") is None or not chromium.exists() or not (node_modules / "playwright-core").is_dir():
        print("viewer_ready: skipped, needs node, chromium and playwright-core (tools/install_browser_deps.sh)")
        return
    folder = cache_dir() / "bench" / "viewer"
    obj, landmarks = big_scan(folder)

    from facereg.viewer.server import CorrectionSession
    from facereg.io.landmarks import read_landmarks_on

    mesh = load_mesh(obj)
    session = CorrectionSession(mesh, read_landmarks_on(landmarks, mesh), out_path=folder / "out.json")
    started = time.perf_counter()
    session.prepare()
    prepare_s = time.perf_counter() - started
    started = time.perf_counter()
    png = png_bytes(mesh.texture)
    png_s = time.perf_counter() - started
    jpeg = session.texture_jpeg()
    header = session.mesh_header()
    # The previous server's JSON mesh payload (positions, normals, uv rounded, faces), for its size.
    n = header["vertex_count"]
    json_mesh_bytes = len(json.dumps({"positions": np.round(np.frombuffer(session.mesh_bytes(), "<f4", 3 * n), 4).tolist(),
                                      "normals": np.round(np.frombuffer(session.mesh_bytes(), "<f4", 3 * n, 12 * n), 4).tolist(),
                                      "uv": np.round(np.frombuffer(session.mesh_bytes(), "<f4", 2 * n, 24 * n), 6).tolist(),
                                      "faces": np.frombuffer(session.mesh_bytes(), "<u4", header["index_count"],
                                                             32 * n).tolist()}))
    runs = [ready_time(obj, landmarks, folder / "out.json", node_modules) for _ in range(args.runs)]
    model_runs = [ready_time(obj, landmarks, folder / "out.json", node_modules, model=True) for _ in range(args.runs)]
    ready = [r["ready_s"] for r in runs]
    first_frame = [r["first_frame_s"] for r in runs]
    model_ready = [r["ready_s"] for r in model_runs]
    model_side = [r["side_s"] for r in model_runs]
    figures = {
        "scan": {"vertices": mesh.vertex_count, "triangles": mesh.face_count, "texture": list(mesh.texture.shape[:2])},
        "ready_s": {"median": float(np.median(ready)), "runs": ready},
        "first_frame_s": {"median": float(np.median(first_frame)), "runs": first_frame},
        "runs": runs,
        "with_model": {"ready_s": {"median": float(np.median(model_ready)), "runs": model_ready},
                       "side_s": {"median": float(np.median(model_side)), "runs": model_side}, "runs": model_runs},
        "prepare_s": prepare_s,
        "texture": {"jpeg_bytes": len(jpeg), "png_bytes": len(png), "png_encode_s_per_request": png_s},
        "mesh": {"binary_bytes": len(session.mesh_bytes()), "json_bytes": json_mesh_bytes},
    }
    print(f"scan: {mesh.vertex_count} vertices, {mesh.face_count} triangles, texture {mesh.texture.shape[1]}x{mesh.texture.shape[0]}")
    print(f"page ready after the CLI's first line: median {np.median(ready):.2f} s over {len(ready)} runs "
          f"({', '.join(f'{r:.2f}' for r in ready)})")
    print(f"first frame on screen (software WebGL, SwiftShader): median {np.median(first_frame):.2f} s "
          f"({', '.join(f'{r:.2f}' for r in first_frame)})")
    print(f"with the model beside it (--model): ready median {np.median(model_ready):.2f} s "
          f"({', '.join(f'{r:.2f}' for r in model_ready)}), model view drawn median {np.median(model_side):.2f} s "
          f"({', '.join(f'{r:.2f}' for r in model_side)})")
    print(f"prepared once before listening: {prepare_s:.2f} s (mesh + JPEG)")
    print(f"texture: JPEG {len(jpeg) / 1e6:.2f} MB once vs PNG {len(png) / 1e6:.2f} MB re-encoded per request "
          f"in {png_s:.2f} s ({len(png) / len(jpeg):.1f}x the bytes)")
    print(f"mesh: binary {len(session.mesh_bytes()) / 1e6:.2f} MB vs JSON {json_mesh_bytes / 1e6:.2f} MB "
          f"({json_mesh_bytes / len(session.mesh_bytes()):.1f}x)")
    out = HERE / "results" / "viewer_ready.json"
    out.write_text(json.dumps(figures, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
