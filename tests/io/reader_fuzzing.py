"""Seed files, byte mutations and reader calls shared by test_fuzz_readers.py and tools/fuzz_readers.py.

A mutation is a short list of edits (flip bits, overwrite, insert, delete, truncate, splice a chunk
of the file elsewhere, replace a number by an extreme one) applied to a valid seed file. Every
reader must turn any result into a parsed object or a FaceRegError. The edits draw their choices from
a ``choose(low, high)`` callable so that the same code serves hypothesis (``data.draw``) and a plain
``random.Random`` in the long runs.
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path
from typing import Callable

import numpy as np

Choose = Callable[[int, int], int]

#: Numbers a mutation may write over a number in the file: the values that break readers.
EXTREME_NUMBERS = (b"nan", b"-nan", b"inf", b"-inf", b"1e30", b"-1e308", b"1e999", b"0", b"-1", b"-2",
                   b"2147483648", b"1000000000", b"99999999999999999999", b"4294967295", b"0.5", b"",
                   b"null", b"\"x\"", b"[]", b"{}")
_NUMBER = re.compile(rb"-?\d+(\.\d+)?([eE][-+]?\d+)?")
EDITS = ("flip", "overwrite", "insert", "delete", "truncate", "splice", "number")


def mutate(data: bytes, choose: Choose) -> bytes:
    """`data` after 1-4 random edits chosen through `choose(low, high)` (inclusive bounds)."""
    out = bytearray(data)
    for _ in range(choose(1, 4)):
        edit = EDITS[choose(0, len(EDITS) - 1)]
        n = len(out)
        if edit == "flip" and n:
            for _ in range(choose(1, 8)):
                out[choose(0, n - 1)] ^= 1 << choose(0, 7)
        elif edit == "overwrite" and n:
            at = choose(0, n - 1)
            out[at:at + 1] = bytes([choose(0, 255)])
        elif edit == "insert":
            at = choose(0, n)
            out[at:at] = bytes(choose(0, 255) for _ in range(choose(1, 16)))
        elif edit == "delete" and n:
            at = choose(0, n - 1)
            del out[at:at + choose(1, max(1, min(n - at, 4096)))]
        elif edit == "truncate" and n:
            del out[choose(0, n - 1):]
        elif edit == "splice" and n:
            start = choose(0, n - 1)
            chunk = bytes(out[start:start + choose(1, 512)])
            at = choose(0, n)
            out[at:at] = chunk
        elif edit == "number":
            matches = list(_NUMBER.finditer(bytes(out[:200_000])))
            if matches:
                match = matches[choose(0, len(matches) - 1)]
                out[match.start():match.end()] = EXTREME_NUMBERS[choose(0, len(EXTREME_NUMBERS) - 1)]
    return bytes(out)


def _seed_mesh():
    """A small textured, wavy grid in mm (face-sized) with a UV seam; 12 x 12 vertices."""
    from facereg.mesh import FaceMesh

    n = 12
    u, v = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n))
    vertices = np.stack([(u - 0.5) * 150, (v - 0.5) * 150, 10 * np.sin(3 * u) * np.cos(2 * v)],
                        axis=-1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1))
    a = (j * n + i).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + n + 1], 1), np.stack([a, a + n + 1, a + n], 1)])
    uv = np.stack([u.ravel(), v.ravel()], axis=1)
    face_uv = faces.copy()
    right = vertices[faces].mean(axis=1)[:, 0] > 0
    uv = np.concatenate([uv, uv * 0.5 + 0.25])
    face_uv[right] += n * n
    texture = np.random.default_rng(0).integers(0, 256, size=(8, 12, 3), dtype=np.uint8)
    return FaceMesh(vertices, faces, uv=uv, face_uv=face_uv, texture=texture)


def fap_samples(shared: Path | None) -> dict[str, Path]:
    """Real .fap/.fdp files (small ones: each kind of writer) of ../shared, or when `shared` is None
    of the copies `facereg data fap-samples` fetched (:func:`facereg.paths.find_data`), when present."""
    if shared is not None:
        folder = shared / "data" / "mpeg4-fap-samples"
    else:
        from facereg.paths import find_data

        folder = find_data("fap-samples")
        if folder is None:
            return {}
    picks = {"fap_greta": folder / "greta" / "AU_Interpolation_2.fap",
             "fap_vreng": folder / "vreng" / "sad.fap",
             "fap_xface": folder / "xface" / "test.fap",
             "fdp_xface": folder / "xface" / "alice.fdp"}
    return {name: path for name, path in picks.items() if path.is_file()}


def make_seeds(folder: Path, *, shared: Path | None = None) -> dict[str, Path]:
    """Write one valid file per reader case into `folder` (each case in its own subfolder)."""
    import trimesh

    from facereg.export.gltf import write_glb
    from facereg.io import save_mesh
    from facereg.io.landmarks import Landmarks, write_landmarks

    mesh = _seed_mesh()
    seeds: dict[str, Path] = {}

    def case(name: str, filename: str) -> Path:
        (folder / name).mkdir(parents=True, exist_ok=True)
        seeds[name] = folder / name / filename
        return seeds[name]

    save_mesh(case("obj", "scan.obj"), mesh)
    plain = type(mesh)(mesh.vertices, mesh.faces,
                       vertex_colors=np.full((mesh.vertex_count, 3), 180, np.uint8))
    save_mesh(case("obj_colours", "scan.obj"), plain)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_colors=plain.vertex_colors, process=False)
    case("ply_ascii", "scan.ply").write_bytes(
        trimesh.exchange.ply.export_ply(tm, encoding="ascii", vertex_normal=False))
    save_mesh(case("ply_binary", "scan.ply"), plain)
    case("stl_binary", "scan.stl").write_bytes(tm.export(file_type="stl"))
    case("stl_ascii", "scan.stl").write_bytes(tm.export(file_type="stl_ascii").encode())
    save_mesh(case("glb_static", "scan.glb"), mesh)
    n = mesh.vertex_count
    write_glb(case("glb_morph", "anim.glb"), vertices=mesh.vertices, faces=mesh.faces, uv=mesh.uv,
              face_uv=mesh.face_uv, texture=mesh.texture,
              morph_targets={"joy": np.tile([0.0, 1.0, 0.0], (n, 1)), "anger": np.tile([1.0, 0, 0], (n, 1))},
              animation=(np.array([0.0, 0.5, 1.0]), np.array([[0, 0], [1, 0.5], [0, 1.0]])))
    corners = mesh.vertices[[0, 11, 143, 132, 66, 70]]
    landmarks = Landmarks("custom", tuple(f"p{i}" for i in range(len(corners))), corners)
    write_landmarks(case("landmarks_json", "points.json"), landmarks)
    write_landmarks(case("landmarks_pp", "points.pp"), landmarks)
    write_landmarks(case("landmarks_ljson", "points.ljson"), landmarks)
    for name, path in fap_samples(shared).items():
        shutil.copyfile(path, case(name, path.name))
    shutil.copyfile(seeds["obj"].with_suffix(".png"), case("png_texture", "texture.png"))
    return seeds


def reader_for(name: str) -> Callable[[Path], object]:
    """The public entry point a user's file of case `name` goes through."""
    if name.startswith(("obj", "ply", "stl", "glb_static")):
        from facereg.io import load_mesh

        return lambda path: load_mesh(path)
    if name == "glb_morph":
        from facereg.export.gltf import read_glb_morphs

        return read_glb_morphs
    if name.startswith("landmarks"):
        from facereg.io.landmarks import read_landmarks_on

        mesh = _landmark_mesh()
        return lambda path: read_landmarks_on(path, mesh)
    if name.startswith("fap"):
        from facereg.mpeg4.describe import describe_fap_file

        return describe_fap_file
    if name.startswith("fdp"):
        from facereg.io.fap import read_fdp

        return read_fdp
    if name == "png_texture":
        from facereg.io.image import read_image

        return read_image
    raise KeyError(name)


_MESH = []


def _landmark_mesh():
    if not _MESH:
        mesh = _seed_mesh()
        mesh.closest_points(mesh.vertices[:1])   # build the search structure once
        _MESH.append(mesh)
    return _MESH[0]
