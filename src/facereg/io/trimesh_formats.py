"""PLY, STL and glTF/GLB through trimesh (vertex order kept: ``process=False``).

PLY: ASCII and binary, per-vertex colours, ``comment TextureFile`` textures with per-vertex UVs.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from facereg.errors import InputFileError, MeshQualityError
from facereg.geometry import split_uv_seams
from facereg.io.atomic import atomic_output
from facereg.io.image import MAX_TEXTURE_PIXELS


def _brief(exc: BaseException, size: int) -> str:
    """An exception's text on one line, at most `size` characters (for a one-line message)."""
    return " ".join(str(exc).split())[:size]


_PLY_SIZES = {"char": 1, "uchar": 1, "int8": 1, "uint8": 1, "short": 2, "ushort": 2, "int16": 2,
              "uint16": 2, "int": 4, "uint": 4, "int32": 4, "uint32": 4, "float": 4, "float32": 4,
              "double": 8, "float64": 8}


def _texture_of(visual, *, path: Path) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(uv (n, 2), image (h, w, 3) uint8) from a trimesh TextureVisuals, or Nones."""
    from PIL import Image

    uv = getattr(visual, "uv", None)
    material = getattr(visual, "material", None)
    image = None
    if material is not None:
        image = getattr(material, "image", None)
        if image is None:
            image = getattr(material, "baseColorTexture", None)
    if image is not None:
        if not isinstance(image, Image.Image):
            return (None if uv is None else np.asarray(uv, dtype=np.float64)), None
        width, height = image.size
        if width * height > MAX_TEXTURE_PIXELS:
            raise InputFileError(f"embedded texture of {width} x {height} pixels is too large to decode "
                                 f"(the limit is {MAX_TEXTURE_PIXELS:,}): resize it", path=path)
        try:
            image = np.asarray(image.convert("RGB"), dtype=np.uint8)
        except (OSError, SyntaxError, ValueError, EOFError, IndexError, TypeError) as exc:
            raise InputFileError(f"cannot decode the embedded texture ({exc.__class__.__name__}: {exc}); "
                                 "re-export the file or pass --no-texture", path=path) from None
    return (None if uv is None else np.asarray(uv, dtype=np.float64)), image


def read_with_trimesh(path: Path, *, load_texture: bool = True) -> dict:
    """Read PLY/STL/GLB/GLTF into FaceMesh keyword arrays (vertices in the file's unit)."""
    import logging

    import trimesh

    path = Path(path)
    declared = _check_ply_header(path) if path.suffix.lower() == ".ply" else None
    log = logging.getLogger("trimesh")
    level = log.level
    log.setLevel(logging.CRITICAL)   # trimesh logs tracebacks of its own fallbacks on corrupt files
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loaded = trimesh.load(str(path), process=False, maintain_order=True)
            if isinstance(loaded, trimesh.Scene):   # dump() decodes embedded images: inside the guard
                loaded = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    except Exception as exc:  # trimesh raises many kinds on corrupt files
        raise InputFileError(f"cannot read {path.suffix} file ({exc.__class__.__name__}: "
                             f"{_brief(exc, 200)}); the file is corrupt or truncated", path=path) from None
    finally:
        log.setLevel(level)
    if isinstance(loaded, list):
        geometries = loaded
        if not geometries:
            raise MeshQualityError("the file holds no triangle mesh", path=path)
        mesh = geometries[0] if len(geometries) == 1 else trimesh.util.concatenate(geometries)
    elif isinstance(loaded, trimesh.Trimesh):
        mesh = loaded
    else:
        raise MeshQualityError(f"the file holds a {type(loaded).__name__}, not a triangle mesh "
                               "(point clouds are not supported)", path=path)
    vertices = np.asarray(mesh.vertices, dtype=np.float64)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    if len(vertices) == 0 or len(faces) == 0:
        raise MeshQualityError("no vertices or no faces: facereg needs a triangle mesh", path=path)
    if declared is not None and declared[0] != len(vertices):
        raise InputFileError(f"the PLY header declares {declared[0]:,} vertices but {len(vertices):,} "
                             "were read (corrupt or truncated file?)", path=path)
    out = {"vertices": vertices, "faces": faces}
    visual = mesh.visual
    if visual.kind == "texture":
        uv, image = _texture_of(visual, path=path) if load_texture else (
            _texture_of_uv_only(visual), None)
        if uv is not None and uv.ndim == 2 and uv.shape == (len(vertices), 2):
            out.update(uv=uv, face_uv=faces)
            if load_texture and image is not None:
                out["texture"] = image
    elif visual.kind == "vertex":
        colors = np.asarray(visual.vertex_colors)
        if colors.ndim == 2 and colors.shape[0] == len(vertices) and colors.shape[1] >= 3:
            out["vertex_colors"] = colors[:, :3].astype(np.uint8)
    return out


def _texture_of_uv_only(visual) -> np.ndarray | None:
    uv = getattr(visual, "uv", None)
    return None if uv is None else np.asarray(uv, dtype=np.float64)


def _check_ply_header(path: Path) -> tuple[int, int]:
    """Catch PLY corruptions with a clear message before trimesh sees the file.

    Checks the header's declared element counts against :data:`MAX_VERTICES` and against the size of
    the data that follows (so a header declaring 1e9 vertices is refused before anything is
    allocated, and a truncated file is an error rather than a smaller mesh). Returns the declared
    (vertex count, face count).
    """
    from facereg.io import MAX_VERTICES

    size = path.stat().st_size
    with open(path, "rb") as handle:
        head = handle.read(65536)
    if not head.startswith(b"ply"):
        raise InputFileError("not a PLY file (it does not start with 'ply')", path=path)
    end = head.find(b"end_header")
    if end < 0:
        raise InputFileError("PLY header has no end_header (corrupt or truncated file)", path=path)
    header = head[:end].decode("latin-1").splitlines()
    data_start = head.find(b"\n", end)
    data_start = size if data_start < 0 else data_start + 1
    fmt = next((line.split()[1] for line in header if line.startswith("format") and len(line.split()) > 1),
               None)
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputFileError(f"PLY format {fmt!r} is not ascii or binary_little/big_endian (corrupt "
                             "header?)", path=path)
    elements: list[list] = []   # [name, count, fixed row bytes, minimal list bytes]
    for line in header:
        tokens = line.split()
        if not tokens:
            continue
        if tokens[0] == "element":
            if len(tokens) != 3 or not (tokens[2].isascii() and tokens[2].isdigit() and len(tokens[2]) < 13):
                raise InputFileError(f"PLY header line {line.strip()!r} is not 'element <name> <count>' "
                                     "(corrupt header?)", path=path)
            elements.append([tokens[1], int(tokens[2]), 0, 0])
        elif tokens[0] == "property":
            if not elements:
                raise InputFileError("PLY header has a property before any element (corrupt header?)",
                                     path=path)
            if len(tokens) == 3 and tokens[1] in _PLY_SIZES:
                elements[-1][2] += _PLY_SIZES[tokens[1]]
            elif len(tokens) == 5 and tokens[1] == "list" and tokens[2] in _PLY_SIZES \
                    and tokens[3] in _PLY_SIZES:
                elements[-1][3] += _PLY_SIZES[tokens[2]] + 3 * _PLY_SIZES[tokens[3]]
            else:
                raise InputFileError(f"PLY header line {line.strip()!r} is not a valid property "
                                     "(corrupt header?)", path=path)
        elif tokens[0] == "comment" and len(tokens) > 1 and tokens[1] == "TextureFile":
            name = line.split("TextureFile", 1)[1].strip()
            if name and not (path.parent / name).is_file():
                raise MeshQualityError(f"texture image {name!r} named in the PLY header is missing; "
                                       "put it beside the PLY", path=path)
    counts = {name: count for name, count, _, _ in elements}
    vertex_count, face_count = counts.get("vertex", 0), counts.get("face", 0)
    if vertex_count > MAX_VERTICES or face_count > 4 * MAX_VERTICES:
        raise MeshQualityError(f"the PLY header declares {vertex_count:,} vertices and {face_count:,} "
                               f"faces, more than facereg handles ({MAX_VERTICES:,} vertices); "
                               "decimate the scan first", path=path)
    remaining = size - data_start
    if fmt == "ascii":
        # Each element row is at least one number and a line end.
        needed = sum(count for _, count, _, _ in elements) * 2
    else:
        needed = sum(count * (row + lists) for _, count, row, lists in elements)
    if remaining < needed:
        raise InputFileError(f"the PLY header declares {vertex_count:,} vertices and {face_count:,} "
                             f"faces but the file ends after {remaining:,} bytes of data (truncated "
                             "file?)", path=path)
    return vertex_count, face_count


def write_ply(path: Path, mesh) -> list[Path]:
    """Binary PLY with per-vertex colours (a texture is baked to vertex colours), atomically."""
    import trimesh

    colors = None
    if mesh.vertex_colors is not None:
        colors = mesh.vertex_colors
    elif mesh.vertex_rgb is not None:
        colors = np.round(mesh.vertex_rgb * 255).astype(np.uint8)
    tm = trimesh.Trimesh(vertices=np.array(mesh.vertices), faces=np.array(mesh.faces),
                         vertex_colors=colors, process=False, validate=False)
    data = trimesh.exchange.ply.export_ply(tm, encoding="binary", vertex_normal=False)
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)
    return [Path(path)]


def write_glb_static(path: Path, mesh) -> list[Path]:
    """A static GLB (texture embedded) through trimesh; glTF is metres, so mm are divided by 1000.

    Animated GLBs with morph targets are written by facereg.export.gltf.
    """
    import trimesh
    from PIL import Image

    vertices = np.array(mesh.vertices) / 1000.0
    if mesh.has_texture:
        # glTF needs one UV per vertex: split vertices along UV seams (corner -> own vertex).
        faces, source_vertex, source_uv = split_uv_seams(mesh.faces, mesh.face_uv)
        material = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(mesh.texture),
                                                       metallicFactor=0.0, roughnessFactor=0.9)
        visual = trimesh.visual.TextureVisuals(uv=mesh.uv[source_uv], material=material)
        tm = trimesh.Trimesh(vertices=vertices[source_vertex], faces=faces,
                             visual=visual, process=False, validate=False)
    else:
        colors = mesh.vertex_colors
        tm = trimesh.Trimesh(vertices=vertices, faces=np.array(mesh.faces), vertex_colors=colors,
                             process=False, validate=False)
    data = tm.export(file_type="glb")
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)
    return [Path(path)]
