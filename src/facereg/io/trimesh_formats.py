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


def _texture_of(visual) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(uv (n, 2), image (h, w, 3) uint8) from a trimesh TextureVisuals, or Nones."""
    uv = getattr(visual, "uv", None)
    material = getattr(visual, "material", None)
    image = None
    if material is not None:
        image = getattr(material, "image", None)
        if image is None:
            image = getattr(material, "baseColorTexture", None)
    if image is not None:
        image = np.asarray(image.convert("RGB"), dtype=np.uint8)
    return (None if uv is None else np.asarray(uv, dtype=np.float64)), image


def read_with_trimesh(path: Path, *, load_texture: bool = True) -> dict:
    """Read PLY/STL/GLB/GLTF into FaceMesh keyword arrays (vertices in the file's unit)."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() == ".ply":
        _check_ply_header(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            loaded = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises many kinds on corrupt files
        raise InputFileError(f"cannot read {path.suffix} file ({exc.__class__.__name__}: {exc}); "
                             f"the file is corrupt or truncated", path=path) from None
    if isinstance(loaded, trimesh.Scene):
        geometries = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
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
    out = {"vertices": vertices, "faces": faces}
    visual = mesh.visual
    if visual.kind == "texture":
        uv, image = _texture_of(visual)
        if uv is not None and len(uv) == len(vertices):
            out.update(uv=uv, face_uv=faces)
            if load_texture and image is not None:
                out["texture"] = image
    elif visual.kind == "vertex":
        out["vertex_colors"] = np.asarray(visual.vertex_colors)[:, :3].astype(np.uint8)
    return out


def _check_ply_header(path: Path) -> None:
    """Catch the commonest PLY corruptions with a clear message before trimesh sees the file."""
    with open(path, "rb") as handle:
        head = handle.read(65536)
    if not head.startswith(b"ply"):
        raise InputFileError("not a PLY file (it does not start with 'ply')", path=path)
    if b"end_header" not in head:
        raise InputFileError("PLY header has no end_header (corrupt or truncated file)", path=path)
    for line in head.split(b"end_header")[0].splitlines():
        if line.startswith(b"comment TextureFile"):
            name = line.split(b"TextureFile", 1)[1].strip().decode("utf-8", "replace")
            if name and not (path.parent / name).is_file():
                raise MeshQualityError(f"texture image {name!r} named in the PLY header is missing; "
                                       "put it beside the PLY", path=path)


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
