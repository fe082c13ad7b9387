"""Mesh I/O benchmark: OBJ and PLY read/write times on scanner-like textured meshes of 30k-240k vertices.

Each mesh is a wavy range-image grid in mm (one UV per vertex, ``f a/a b/b c/c`` faces, a texture
twice the grid's resolution), as the synthetic scanner writes them. Figures, best of --repeat runs:

* ``read_obj``: facereg.io.obj.read_obj (texture decoding excluded: ``load_texture=False``);
* ``floor``: the bytes read plus the ``v`` block parsed with one np.fromstring call, the least any
  OBJ parser must do;
* ``trimesh``: ``trimesh.load(..., process=False, maintain_order=True)``, the peer a user could pick,
  and whether its vertex order and count match ours;
* ``igl``: libigl's C++ ``readOBJ`` (another peer; it refuses files mixing triangles and quads);
* ``baseline`` (with --baseline FILE): the read_obj of another version of obj.py, e.g. the previous
  one (``git show <commit>:src/facereg/io/obj.py > /tmp/old_obj.py``);
* ``write_obj``: facereg.io.obj.write_obj (OBJ text, MTL and the PNG), and the OBJ text alone;
* PLY (binary, vertex colours) read through load_mesh and written with save_mesh.

    PYTHONPATH=src python bench/mesh_io.py [--sizes 30000,90000,240000] [--repeat 3] [--baseline FILE]

Writes bench/results/mesh_io.json.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from facereg.io import load_mesh, save_mesh
from facereg.io.obj import format_faces, format_rows, read_obj, write_obj
from facereg.mesh import FaceMesh

RESULTS = Path(__file__).parent / "results" / "mesh_io.json"


def scanner_mesh(vertex_count: int, *, seed: int = 0) -> FaceMesh:
    """A (h x w) grid of about `vertex_count` vertices, 200 x 250 mm, with per-vertex UVs."""
    width = int(round(np.sqrt(vertex_count * 0.8)))
    height = int(round(vertex_count / width))
    u, v = np.meshgrid(np.linspace(0, 1, width), np.linspace(0, 1, height))
    rng = np.random.default_rng(seed)
    depth = -640 + 40 * np.cos(2.5 * (u - 0.5)) * np.cos(2 * (v - 0.5)) + rng.normal(0, 0.1, u.shape)
    vertices = np.stack([(u - 0.5) * 200, (v - 0.5) * 250, depth], axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(width - 1), np.arange(height - 1))
    a = (j * width + i).ravel()
    faces = np.concatenate([np.stack([a, a + width, a + 1], 1), np.stack([a + 1, a + width, a + width + 1], 1)])
    uv = np.stack([u.ravel(), 1 - v.ravel()], axis=1)
    texture = rng.integers(0, 256, size=(2 * height, 2 * width, 3), dtype=np.uint8)
    return FaceMesh(vertices, faces, uv=uv, face_uv=faces, texture=texture)


def floor_read(path: Path) -> np.ndarray:
    """Read the bytes and parse only the ``v`` block (one np.fromstring): the least a parser does."""
    data = path.read_bytes()
    start = data.index(b"\nv ") + 1
    end = data.index(b"\nvt ", start)
    return np.fromstring(data[start:end].replace(b"v ", b""), dtype=np.float64, sep=" ").reshape(-1, 3)


def best_of(repeat: int, function, *args, **kwargs) -> float:
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        function(*args, **kwargs)
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="30000,90000,240000")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--baseline", type=Path, help="an obj.py whose read_obj/write_obj to time too")
    args = parser.parse_args()
    import trimesh

    baseline = None
    if args.baseline:
        spec = importlib.util.spec_from_file_location("facereg.io._baseline_obj", args.baseline)
        baseline = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(baseline)
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for size in [int(s) for s in args.sizes.split(",")]:
            mesh = scanner_mesh(size)
            obj = Path(folder) / f"scan{size}.obj"
            write_obj(obj, mesh)
            ours = read_obj(obj, load_texture=False)
            row = {"vertices": mesh.vertex_count, "faces": mesh.face_count,
                   "obj_mb": round(obj.stat().st_size / 1e6, 1)}
            row["floor_s"] = best_of(args.repeat, floor_read, obj)
            row["read_obj_s"] = best_of(args.repeat, read_obj, obj, load_texture=False)
            row["load_mesh_s"] = best_of(args.repeat, load_mesh, obj)
            start = time.perf_counter()
            loaded = trimesh.load(str(obj), process=False, maintain_order=True)
            row["trimesh_s"] = time.perf_counter() - start
            row["trimesh_same_vertices"] = bool(len(loaded.vertices) == len(ours["vertices"]) and np.allclose(
                loaded.vertices, ours["vertices"]))
            import igl

            row["igl_s"] = best_of(args.repeat, igl.readOBJ, str(obj))
            if baseline is not None:
                row["baseline_read_s"] = best_of(args.repeat, baseline.read_obj, obj, load_texture=False)
                before = baseline.read_obj(obj, load_texture=False)
                row["baseline_same_arrays"] = all(np.array_equal(before[k], ours[k]) for k in ours)
            row["write_obj_s"] = best_of(args.repeat, write_obj, Path(folder) / "out.obj", mesh)
            row["format_obj_text_s"] = best_of(args.repeat, lambda: format_rows("v", mesh.vertices, "%.6f")
                                               + format_rows("vt", mesh.uv, "%.7f")
                                               + format_faces(mesh.faces, mesh.face_uv))
            if baseline is not None and hasattr(baseline, "write_obj"):
                row["baseline_write_s"] = best_of(args.repeat, baseline.write_obj, Path(folder) / "old.obj", mesh)
            plain = FaceMesh(mesh.vertices, mesh.faces, vertex_colors=np.full((mesh.vertex_count, 3), 200, np.uint8))
            ply = Path(folder) / f"scan{size}.ply"
            row["write_ply_s"] = best_of(args.repeat, save_mesh, ply, plain)
            row["read_ply_s"] = best_of(args.repeat, load_mesh, ply)
            rows.append(row)
            print(f"{row['vertices']:>8,} v {row['obj_mb']:5.1f} MB  floor {row['floor_s']:.3f} s  "
                  f"read_obj {row['read_obj_s']:.3f} s ({row['read_obj_s'] / row['floor_s']:.1f}x floor)  "
                  f"load_mesh {row['load_mesh_s']:.3f} s  trimesh {row['trimesh_s']:.3f} s "
                  f"(same order: {row['trimesh_same_vertices']})  igl {row['igl_s']:.3f} s"
                  + (f"  baseline {row['baseline_read_s']:.3f} s ({row['baseline_read_s'] / row['read_obj_s']:.1f}x "
                     f"ours)" if baseline is not None else "")
                  + f"  write_obj {row['write_obj_s']:.3f} s (text {row['format_obj_text_s']:.3f} s)"
                  + (f" baseline {row['baseline_write_s']:.3f} s" if "baseline_write_s" in row else "")
                  + f"  ply read {row['read_ply_s']:.3f} s write {row['write_ply_s']:.3f} s", flush=True)
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps({"note": "best of %d runs; shared 2-core machine, noisy" % args.repeat,
                                   "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
