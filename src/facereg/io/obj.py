"""Wavefront OBJ (+ MTL + texture image) reader and writer.

Our own reader, not trimesh's, because a registered mesh must come back with its vertices in the
order they were written: trimesh's OBJ loader splits vertices at UV seams and renumbers them.
Handles ``v`` (with optional per-vertex RGB), ``vt``, ``f`` in every index form (``v``, ``v/vt``,
``v//vn``, ``v/vt/vn``, negative indices), quads and polygons (fan-triangulated), ``mtllib`` /
``usemtl`` / ``map_Kd``.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from facereg.errors import InputFileError, MeshQualityError
from facereg.io.atomic import atomic_output
from facereg.io.image import read_image, write_png

_MAP_OPTIONS_WITH_ARGS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1,
                          "-imfchan": 1, "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1}


def _decode(data: bytes) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _floats(rows: list[str], width: int, *, path: Path, what: str, line_numbers: list[int]) -> np.ndarray:
    """Parse rows of whitespace-separated numbers, keeping the first `width` of each."""
    if not rows:
        return np.zeros((0, width))
    counts = np.fromiter((r.count(" ") for r in rows), dtype=np.int64, count=len(rows))
    try:
        if np.all(counts == counts[0]):
            values = np.array(" ".join(rows).split(), dtype=np.float64)
            per_row = values.size // len(rows)
            if per_row < width or values.size != per_row * len(rows):
                raise ValueError
            return values.reshape(len(rows), per_row)
        return np.array([[float(t) for t in r.split()[:width]] for r in rows], dtype=np.float64)
    except ValueError:
        for row, line in zip(rows, line_numbers):
            try:
                numbers = [float(t) for t in row.split()]
            except ValueError:
                numbers = []
            if len(numbers) < width:
                raise InputFileError(f"line {line}: cannot read {what} {row.strip()!r} (corrupt or "
                                     f"truncated file?)", path=path) from None
        raise InputFileError(f"cannot read the {what} lines (corrupt file?)", path=path) from None


def _parse_face_corners(tokens: list[str], *, path: Path, line: int):
    """One face line's corners -> (vertex indices, uv indices or None)."""
    v, t = [], []
    for token in tokens:
        parts = token.split("/")
        try:
            v.append(int(parts[0]))
            t.append(int(parts[1]) if len(parts) > 1 and parts[1] else 0)
        except ValueError:
            raise InputFileError(f"line {line}: cannot read face corner {token!r} (corrupt or "
                                 f"truncated file?)", path=path) from None
    return v, t


def _parse_faces(face_rows: list[tuple[int, str, int, int]], *, path: Path, vertex_count: int,
                 uv_count: int):
    """Face rows (line number, text, #v so far, #vt so far) -> triangles, uv triangles, line per triangle."""
    groups: dict[int, list[int]] = defaultdict(list)
    for i, (_, text, _, _) in enumerate(face_rows):
        groups[text.count(" ") + 1].append(i)
    tri_v, tri_t, tri_row = [], [], []
    for corner_count, members in groups.items():
        if corner_count < 3:
            line = face_rows[members[0]][0]
            raise InputFileError(f"line {line}: a face needs at least 3 corners", path=path)
        texts = [face_rows[i][1] for i in members]
        first = texts[0].split(" ", 1)[0]
        slashes = first.count("/")
        fast = all(t.count("/") == slashes * corner_count for t in texts)
        v_idx = t_idx = None
        if fast:
            try:
                joined = " ".join(texts)
                if slashes == 0:
                    v_idx = np.array(joined.split(), dtype=np.int64).reshape(-1, corner_count)
                elif "//" in first:
                    values = np.array(joined.replace("//", " ").split(), dtype=np.int64)
                    v_idx = values.reshape(-1, corner_count, 2)[:, :, 0]
                else:
                    values = np.array(joined.replace("/", " ").split(), dtype=np.int64)
                    values = values.reshape(-1, corner_count, slashes + 1)
                    v_idx, t_idx = values[:, :, 0], values[:, :, 1]
                if v_idx.shape[0] != len(members):
                    raise ValueError
            except ValueError:
                fast = False
        if not fast or (v_idx < 0).any() or (t_idx is not None and (t_idx < 0).any()):
            v_rows, t_rows = [], []
            for i in members:
                line, text, v_before, t_before = face_rows[i]
                v, t = _parse_face_corners(text.split(), path=path, line=line)
                v_rows.append([x if x > 0 else v_before + x + 1 for x in v])
                t_rows.append([x if x > 0 else (t_before + x + 1 if x < 0 else 0) for x in t])
            v_idx = np.array(v_rows, dtype=np.int64)
            t_idx = np.array(t_rows, dtype=np.int64) if np.any(np.array(t_rows)) else None
        # Fan triangulation (0, i, i+1): exact for convex quads, the scanner and ICT case.
        fan = np.array([[0, i, i + 1] for i in range(1, corner_count - 1)])
        tri_v.append(v_idx[:, fan].reshape(-1, 3))
        tri_t.append(t_idx[:, fan].reshape(-1, 3) if t_idx is not None else
                     np.zeros((len(members) * len(fan), 3), dtype=np.int64))
        tri_row.append(np.repeat(np.asarray(members), len(fan)))
    order = np.argsort(np.concatenate(tri_row), kind="stable")   # keep the file's face order
    faces = np.concatenate(tri_v)[order] - 1
    uv_faces = np.concatenate(tri_t)[order] - 1
    rows = np.concatenate(tri_row)[order]
    bad = (faces < 0) | (faces >= vertex_count)
    if bad.any():
        k = int(np.argmax(bad.any(axis=1)))
        line = face_rows[rows[k]][0]
        raise InputFileError(f"line {line}: face refers to vertex {int(faces[k][bad[k]][0]) + 1}, but "
                             f"the file has {vertex_count} vertices (corrupt or truncated file?)",
                             path=path)
    if uv_count and (uv_faces >= 0).all():
        if (uv_faces >= uv_count).any():
            k = int(np.argmax((uv_faces >= uv_count).any(axis=1)))
            line = face_rows[rows[k]][0]
            raise InputFileError(f"line {line}: face refers to texture coordinate "
                                 f"{int(uv_faces[k].max()) + 1}, but the file has {uv_count}", path=path)
        return faces, uv_faces
    return faces, None


def _read_mtl_texture(mtl_path: Path, *, obj_path: Path) -> tuple[Path | None, str | None]:
    """The map_Kd image of the first material that has one."""
    if not mtl_path.is_file():
        raise InputFileError(f"material file {mtl_path.name!r} named by mtllib is missing; put it "
                             f"beside the OBJ or pass --no-texture", path=obj_path)
    for raw in _decode(mtl_path.read_bytes()).splitlines():
        tokens = raw.strip().split()
        if tokens and tokens[0].lower() == "map_kd" and len(tokens) > 1:
            rest, i = tokens[1:], 0
            while i < len(rest) and rest[i] in _MAP_OPTIONS_WITH_ARGS:
                i += 1 + _MAP_OPTIONS_WITH_ARGS[rest[i]]
            name = " ".join(rest[i:]).replace("\\", "/")
            return mtl_path.parent / name, name
    return None, None


def _scan_lines(text: str):
    """Statement lines of an OBJ by kind, with their 1-based line numbers.

    Files written by scanners and tools have one space between tokens and none in front: those take
    the fast path (prefix tests in comprehensions). Anything else (tabs, runs of spaces, leading
    blanks) goes through the per-line normalising path.
    """
    lines = text.splitlines()
    regular = "\t" not in text and "  " not in text and "\n " not in text and not text.startswith(" ")
    if regular:
        v_lines = [i for i, line in enumerate(lines) if line.startswith("v ")]
        vt_lines = [i for i, line in enumerate(lines) if line.startswith("vt ")]
        f_lines = [i for i, line in enumerate(lines) if line.startswith("f ")]
        v_rows = [lines[i][2:].rstrip() for i in v_lines]
        vt_rows = [lines[i][3:].rstrip() for i in vt_lines]
        v_before = np.searchsorted(v_lines, f_lines)
        t_before = np.searchsorted(vt_lines, f_lines)
        face_rows = [(i + 1, lines[i][2:].rstrip(), int(a), int(b))
                     for i, a, b in zip(f_lines, v_before, t_before)]
        mtllibs = [line[7:].strip() for line in lines if line.startswith("mtllib ")]
        return v_rows, [i + 1 for i in v_lines], vt_rows, [i + 1 for i in vt_lines], face_rows, mtllibs
    v_rows, v_lines, vt_rows, vt_lines, face_rows, mtllibs = [], [], [], [], [], []
    for number, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line[0] == "#":
            continue
        key, _, rest = line.partition(" ")
        rest = " ".join(rest.split())
        if key == "v":
            v_rows.append(rest)
            v_lines.append(number)
        elif key == "vt":
            vt_rows.append(rest)
            vt_lines.append(number)
        elif key == "f":
            face_rows.append((number, rest, len(v_rows), len(vt_rows)))
        elif key == "mtllib":
            mtllibs.append(rest)
    return v_rows, v_lines, vt_rows, vt_lines, face_rows, mtllibs


def read_obj(path: Path, *, load_texture: bool = True) -> dict:
    """Read an OBJ file into FaceMesh keyword arrays (vertices in the file's unit).

    Returns a dict with ``vertices``, ``faces`` and, when present, ``uv``/``face_uv``,
    ``texture``/``texture_name`` and ``vertex_colors``.
    """
    path = Path(path)
    text = _decode(path.read_bytes())
    v_rows, v_lines, vt_rows, vt_lines, face_rows, mtllibs = _scan_lines(text)
    vertices = _floats(v_rows, 3, path=path, what="vertex", line_numbers=v_lines)
    out: dict = {}
    if vertices.shape[1] >= 6:
        colors = vertices[:, 3:6]
        out["vertex_colors"] = np.clip(np.round(colors * (255.0 if colors.max() <= 1.0 else 1.0)),
                                       0, 255).astype(np.uint8)
    vertices = vertices[:, :3]
    if len(vertices) == 0 or not face_rows:
        raise MeshQualityError("no vertices or no faces: facereg needs a triangle or quad mesh "
                               "(point clouds are not supported)", path=path)
    uv = _floats(vt_rows, 2, path=path, what="texture coordinate", line_numbers=vt_lines)[:, :2]
    faces, uv_faces = _parse_faces(face_rows, path=path, vertex_count=len(vertices), uv_count=len(uv))
    out.update(vertices=vertices, faces=faces)
    if uv_faces is not None:
        out.update(uv=uv, face_uv=uv_faces)
    if load_texture and mtllibs and uv_faces is not None:
        for lib in mtllibs:
            image_path, name = _read_mtl_texture(path.parent / lib, obj_path=path)
            if image_path is not None:
                if not image_path.is_file():
                    raise MeshQualityError(f"texture image {name!r} named in {lib} is missing; put it "
                                           f"beside the material file or pass --no-texture", path=path)
                out["texture"] = read_image(image_path)
                out["texture_name"] = image_path.name
                break
    return out


def format_rows(prefix: str, array: np.ndarray, fmt: str) -> str:
    """OBJ lines ``prefix v1 v2 ...`` for each row of `array`, each value formatted with `fmt`.

    One %-format over the whole array runs in C: ~20x faster than np.savetxt's per-row loop.
    """
    if len(array) == 0:
        return ""
    line = prefix + " " + " ".join([fmt] * array.shape[1]) + "\n"
    return (line * len(array)) % tuple(np.asarray(array).ravel().tolist())


def format_faces(faces: np.ndarray, face_uv: np.ndarray | None) -> str:
    """``f`` lines (1-based) for triangles, with per-corner UV indices when given."""
    if face_uv is None:
        return format_rows("f", faces + 1, "%d")
    corners = np.stack([faces + 1, face_uv + 1], axis=2).reshape(len(faces), 6)
    return ("f %d/%d %d/%d %d/%d\n" * len(faces)) % tuple(corners.ravel().tolist())


def write_obj(path: Path, mesh, *, header: str = "written by facereg") -> list[Path]:
    """Write `mesh` as OBJ (+ MTL + PNG when it has a texture), atomically; vertex order kept.

    Vertices are written in mm; UVs per corner, so seams survive. Returns the files written.
    """
    path = Path(path)
    parts = [f"# {line}\n" for line in header.splitlines()]
    written = [path]
    has_texture = mesh.texture is not None and mesh.uv is not None
    if has_texture:
        mtl_path, png_path = path.with_suffix(".mtl"), path.with_suffix(".png")
        parts.append(f"mtllib {mtl_path.name}\n")
    if mesh.vertex_colors is not None and not has_texture:
        parts.append(format_rows("v", np.hstack([mesh.vertices, mesh.vertex_colors / 255.0]), "%.6f"))
    else:
        parts.append(format_rows("v", mesh.vertices, "%.6f"))
    if mesh.uv is not None:
        parts.append(format_rows("vt", mesh.uv, "%.7f"))
    if has_texture:
        parts.append("usemtl material_0\n")
    parts.append(format_faces(mesh.faces, mesh.face_uv))
    if has_texture:
        write_png(png_path, mesh.texture)
        with atomic_output(mtl_path) as tmp:
            tmp.write_text("newmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\n"
                           f"map_Kd {png_path.name}\n")
        written += [mtl_path, png_path]
    with atomic_output(path) as tmp:
        tmp.write_text("".join(parts))
    return written
