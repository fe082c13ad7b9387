"""Reading and writing meshes, landmarks and FAP streams.

:func:`load_mesh` is the one entry point for meshes: it picks the reader by extension, checks the
arrays (finite, in range, non-empty), converts the unit to millimetres and returns a FaceMesh.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facereg.errors import InputFileError, MeshQualityError, UnitsError
from facereg.mesh import FaceMesh
from facereg.units import MM_PER_UNIT, resolve_unit
from facereg.io.obj import read_obj, write_obj
from facereg.io.trimesh_formats import read_with_trimesh, write_glb_static, write_ply

_READERS = {".obj": read_obj, ".ply": read_with_trimesh, ".stl": read_with_trimesh,
            ".glb": read_with_trimesh, ".gltf": read_with_trimesh}
_WRITERS = {".obj": write_obj, ".ply": write_ply, ".glb": write_glb_static}

#: Largest mesh accepted (vertices); bigger scans should be decimated first.
MAX_VERTICES = 20_000_000


def looks_false_colour(rgb: np.ndarray) -> bool:
    """True when vertex colours look like a false-colour map rather than skin.

    Skin, lips, brows and eyes have hues from red through orange to yellow and low-saturation
    greys; a false-colour (jet-like) map puts much of the surface in saturated green, cyan and blue.
    Rule: more than 20 % of vertices with saturation > 0.35 and hue in [75, 285] degrees.
    """
    if rgb is None or len(rgb) == 0:
        return False
    rgb = np.asarray(rgb, dtype=np.float64)[:, :3] / 255.0
    high, low = rgb.max(axis=1), rgb.min(axis=1)
    chroma = high - low
    saturation = np.divide(chroma, high, out=np.zeros_like(chroma), where=high > 0)
    r, g, b = rgb.T
    safe = np.where(chroma > 0, chroma, 1.0)
    hue = np.where(high == r, ((g - b) / safe) % 6, np.where(high == g, (b - r) / safe + 2,
                                                              (r - g) / safe + 4)) * 60.0
    cold = (saturation > 0.35) & (hue >= 75) & (hue <= 285) & (chroma > 0)
    return bool(cold.mean() > 0.20)


def _check_arrays(arrays: dict, *, path: Path) -> None:
    """Shapes, index ranges and finiteness of a reader's arrays, whatever the format said."""
    vertices, faces = arrays["vertices"], arrays["faces"]
    if len(vertices) > MAX_VERTICES:
        raise MeshQualityError(f"{len(vertices):,} vertices is more than facereg handles "
                               f"({MAX_VERTICES:,}); decimate the scan first", path=path)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 \
            or len(vertices) == 0 or len(faces) == 0:
        raise MeshQualityError("no vertices or no triangles: facereg needs a triangle or quad mesh "
                               "(point clouds are not supported)", path=path)
    if not np.isfinite(vertices).all():      # one flat test; the per-vertex one for the message
        finite = np.isfinite(vertices).all(axis=1)
        raise MeshQualityError(f"{int((~finite).sum())} vertices have NaN or infinite coordinates "
                               f"(first: vertex {int(np.argmin(finite))}); repair or re-export the "
                               "scan", path=path)
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise InputFileError(f"a triangle refers to vertex {int(faces.max()) if faces.max() >= len(vertices) else int(faces.min())} "
                             f"but the file has {len(vertices)} vertices (corrupt or truncated file?)",
                             path=path)
    uv, face_uv = arrays.get("uv"), arrays.get("face_uv")
    if uv is not None and face_uv is not None:
        if uv.ndim != 2 or uv.shape[1] != 2 or face_uv.shape != faces.shape or len(uv) == 0 \
                or face_uv.min() < 0 or face_uv.max() >= len(uv) or not np.isfinite(uv).all():
            raise InputFileError("texture coordinates are missing, out of range or not finite (corrupt "
                                 "file?); re-export the scan or pass --no-texture", path=path)
    colors = arrays.get("vertex_colors")
    if colors is not None and (colors.ndim != 2 or len(colors) != len(vertices)):
        raise InputFileError(f"{len(colors)} vertex colours for {len(vertices)} vertices (corrupt "
                             "file?)", path=path)
    texture = arrays.get("texture")
    if texture is not None and (texture.ndim != 3 or texture.shape[2] != 3 or texture.size == 0):
        raise InputFileError(f"texture image of shape {texture.shape} is not an RGB image", path=path)


def load_mesh(path: Path | str, *, unit: str | None = None, load_texture: bool = True,
              false_colour: bool | None = None) -> FaceMesh:
    """Read a mesh file into a FaceMesh in millimetres.

    Parameters
    ----------
    path : path to .obj (+ .mtl + texture), .ply, .stl, .glb or .gltf
    unit : 'm', 'cm', 'mm' or 'um', optional
        Unit of the file; guessed from the size of the face when omitted.
    load_texture : bool
        False ignores the texture image (and a missing one).
    false_colour : bool, optional
        Whether the vertex colours are a false-colour map; detected when omitted.

    Raises
    ------
    InputFileError, MeshQualityError, UnitsError
        With a one-line message naming the file.
    """
    path = Path(path)
    reader = _READERS.get(path.suffix.lower())
    if reader is None:
        raise InputFileError(f"unsupported format {path.suffix or '(no extension)'!r}; use one of "
                             f"{', '.join(sorted(_READERS))}", path=path)
    if not path.is_file():
        raise InputFileError("file not found" if not path.exists() else "not a file", path=path)
    try:
        arrays = reader(path, load_texture=load_texture)
    except (InputFileError, MeshQualityError) as exc:
        exc.path = exc.path or path
        raise
    _check_arrays(arrays, path=path)
    vertices = arrays["vertices"]
    used = np.zeros(len(vertices), dtype=bool)      # a mask, not np.unique: no sort of 3 x faces
    used[arrays["faces"].ravel()] = True
    # The bounding box from contiguous coordinate rows: a reduction along axis 0 of an (n, 3) array
    # is ~50x slower than along a row, and np.ptp made three of them here (with the unit's).
    coordinates = vertices[used].T.copy()
    low, high = coordinates.min(axis=1), coordinates.max(axis=1)
    extent = high - low
    if np.count_nonzero(extent > 0) < 2:
        raise MeshQualityError("all vertices are (nearly) on one line or point: degenerate mesh",
                               path=path)
    try:
        # the unit depends on the extent only: the box's two corners have the vertices' extent
        source_unit = resolve_unit(np.stack([low, high]), unit, what="mesh")
    except UnitsError as exc:
        exc.path = path
        raise
    arrays["vertices"] = vertices * MM_PER_UNIT[source_unit]
    colors = arrays.get("vertex_colors")
    if false_colour is None:
        false_colour = colors is not None and looks_false_colour(colors)
    return FaceMesh(**arrays, colors_are_false=bool(false_colour), source_unit=source_unit,
                    name=str(path))


def save_mesh(path: Path | str, mesh: FaceMesh) -> list[Path]:
    """Write `mesh` (mm) by extension: .obj (+ .mtl + .png), .ply or .glb; atomic. Returns files."""
    path = Path(path)
    writer = _WRITERS.get(path.suffix.lower())
    if writer is None:
        raise InputFileError(f"cannot write {path.suffix or '(no extension)'!r}; use one of "
                             f"{', '.join(sorted(_WRITERS))}", path=path)
    return writer(path, mesh)


__all__ = ["load_mesh", "save_mesh", "looks_false_colour", "read_obj", "write_obj", "write_ply",
           "write_glb_static", "MAX_VERTICES"]
