"""OBJ sequences: one Wavefront OBJ per animation frame, sharing one material and texture.

A small writer of its own (positions, UVs, faces, one material) so that exporting a 300-frame
animation does not go through a mesh object per frame. Coordinates are written in millimetres,
facereg's unit (OBJ has no unit field; facereg's readers detect mm from the face size).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike

from facereg._validate import as_faces, as_points
from facereg.io.atomic import atomic_write_bytes
from facereg.io.image import png_bytes
from facereg.io.obj import format_faces, format_rows


def write_obj_sequence(folder: str | os.PathLike, frames: ArrayLike, faces: ArrayLike, *,
                       uv: ArrayLike | None = None, face_uv: ArrayLike | None = None,
                       texture: ArrayLike | None = None, names: Sequence[str] | None = None,
                       material_name: str = "face", progress: Callable[[int, int], None] | None = None
                       ) -> list[Path]:
    """Write each frame of an animation as ``folder/<name>.obj`` (mm), with one shared .mtl and .png.

    Parameters
    ----------
    folder : path-like
        Output folder (created). Every file is written atomically.
    frames : (f, n, 3) float
        Vertex positions of each frame in mm (same topology); an (n, 3) array is one frame.
    faces : (m, 3) int
        Triangles indexing the vertices.
    uv : (n, 2) or (k, 2) float, optional
        Texture coordinates, v up; per vertex when `face_uv` is None, else indexed by `face_uv`.
    face_uv : (m, 3) int, optional
        UV index of each triangle corner.
    texture : (h, w, 3) uint8, optional
        Written once as ``<material_name>.png`` and referenced from ``<material_name>.mtl``.
    names : sequence of str, optional
        File stem of each frame; default ``frame_0000``, ``frame_0001``, ...
    material_name : str
        Stem of the shared .mtl and .png files.
    progress : callable(done, total), optional
        Called after each frame is written.

    Returns
    -------
    list of Path
        The OBJ files, in frame order.
    """
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim == 2:
        frames = frames[None]
    if frames.ndim != 3 or frames.shape[2] != 3:
        raise ValueError(f"frames must have shape (f, n, 3), got {frames.shape}")
    if not np.isfinite(frames).all():
        raise ValueError("frames contain NaN or infinite values")
    frame_count, vertex_count = frames.shape[:2]
    faces = as_faces(faces, vertex_count=vertex_count)
    names = [f"frame_{i:04d}" for i in range(frame_count)] if names is None else [str(s) for s in names]
    if len(names) != frame_count or len(set(names)) != frame_count:
        raise ValueError(f"names must be {frame_count} distinct file stems, got {len(names)}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)

    header = "# facereg OBJ sequence frame; units: mm\n"
    uv_block = ""
    if uv is not None:
        if face_uv is None:
            uv = as_points(uv, name="uv", dim=2, count=vertex_count)
            corner_uv = faces
        else:
            uv = as_points(uv, name="uv", dim=2)
            corner_uv = as_faces(face_uv, vertex_count=len(uv), name="face_uv")
            if corner_uv.shape != faces.shape:
                raise ValueError(f"face_uv must have shape {faces.shape}, got {corner_uv.shape}")
        uv_block = format_rows("vt", uv, "%.6f")
        face_block = format_faces(faces, corner_uv)
    else:
        face_block = format_faces(faces, None)
    if texture is not None:
        image = np.asarray(texture)
        if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
            raise ValueError(f"texture must be (h, w, 3) uint8, got {image.shape} {image.dtype}")
        atomic_write_bytes(folder / f"{material_name}.png", png_bytes(image[:, :, :3]))
    mtl = f"newmtl {material_name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\n"
    if texture is not None:
        mtl += f"map_Kd {material_name}.png\n"
    atomic_write_bytes(folder / f"{material_name}.mtl", mtl.encode())
    tail = f"mtllib {material_name}.mtl\n"
    face_header = f"usemtl {material_name}\n"

    paths = []
    for i, (frame, stem) in enumerate(zip(frames, names)):
        text = header + tail + format_rows("v", frame, "%.5f") + uv_block + face_header + face_block
        path = folder / f"{stem}.obj"
        atomic_write_bytes(path, text.encode())
        paths.append(path)
        if progress is not None:
            progress(i + 1, frame_count)
    return paths
