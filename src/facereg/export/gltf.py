"""glTF 2.0 binary (.glb) writer and reader for one face mesh with morph targets and an animation.

trimesh cannot write morph targets, so the file is assembled with pygltflib. Conventions:

* **Units**: glTF is metres by specification (glTF 2.0 section 3.4), so positions and morph
  displacements given in mm are multiplied by 0.001 on writing and by 1000 on reading.
* **Axes**: the face frame (+y up, +z toward the viewer) is glTF's own, so no rotation is applied.
* **UVs**: facereg's v points up (OBJ convention); glTF's origin is the top-left image corner, so
  TEXCOORD_0 stores (u, 1 - v). The texture is embedded as a PNG, row 0 at the top.
* **Seams**: per-corner UVs (`uv` + `face_uv`) are turned into per-vertex ones by splitting every
  vertex that has more than one UV; :class:`GlbInfo.source_vertex` maps written vertices back.
* **Morph targets**: one per entry of `morph_targets`, named in ``mesh.extras.targetNames`` (read by
  three.js and Blender); POSITION deltas always, NORMAL deltas unless ``morph_normals=False``: the
  normals are recomputed on each deformed face, so base + delta is the deformed face's normal.
* **Normals**: unit length everywhere (:func:`unit_normals`), also at degenerate triangles.
* **Animation**: one LINEAR sampler on the node's morph weights, keyframe times in seconds.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np
import pygltflib
from numpy.typing import ArrayLike, NDArray

from facereg import geometry
from facereg._validate import as_faces, as_points
from facereg.errors import InputFileError
from facereg.geometry import split_uv_seams
from facereg.io.atomic import atomic_write_bytes
from facereg.io.image import decode_image, png_bytes

MM_PER_M = 1000.0

_FLOAT = pygltflib.FLOAT
_UINT = pygltflib.UNSIGNED_INT
_COMPONENT_DTYPES = {
    pygltflib.FLOAT: np.float32, pygltflib.UNSIGNED_INT: np.uint32, pygltflib.UNSIGNED_SHORT: np.uint16,
    pygltflib.UNSIGNED_BYTE: np.uint8, pygltflib.SHORT: np.int16, pygltflib.BYTE: np.int8,
}
_TYPE_WIDTH = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4}


class GlbInfo(NamedTuple):
    """What :func:`write_glb` wrote."""

    path: Path
    vertex_count: int                     # vertices in the file (after seam splitting)
    face_count: int
    target_names: list[str]
    source_vertex: NDArray[np.int64]      # (vertex_count,) input vertex each written vertex copies
    byte_count: int


class GlbMorphs(NamedTuple):
    """Arrays read back from a GLB by :func:`read_glb_morphs` (first mesh, first primitive)."""

    vertices: NDArray[np.float64]          # (n, 3) mm
    faces: NDArray[np.int64]               # (m, 3)
    target_names: list[str]
    displacements: NDArray[np.float64]     # (t, n, 3) mm, one row per morph target
    times_s: NDArray[np.float64] | None    # (k,) keyframe times of the first animation, or None
    weights: NDArray[np.float64] | None    # (k, t) morph weights at those times, or None
    uv: NDArray[np.float64] | None         # (n, 2), v up (facereg convention)
    texture: NDArray[np.uint8] | None      # (h, w, 3)
    normals: NDArray[np.float64] | None    # (n, 3) unit


def _srgb_to_linear(rgb: NDArray) -> NDArray[np.float64]:
    # COLOR_0 is linear by the spec; scan colours are sRGB-encoded bytes.
    c = np.asarray(rgb, dtype=np.float64) / 255.0
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


class _Blob:
    """Binary chunk builder: every bufferView starts 4-byte aligned (glTF 2.0 section 3.6.2.4)."""

    def __init__(self, gltf: pygltflib.GLTF2):
        self.gltf = gltf
        self.parts: list[bytes] = []
        self.length = 0

    def view(self, data: bytes, *, target: int | None = None) -> int:
        pad = (-self.length) % 4
        if pad:
            self.parts.append(b"\x00" * pad)
            self.length += pad
        self.gltf.bufferViews.append(pygltflib.BufferView(buffer=0, byteOffset=self.length,
                                                          byteLength=len(data), target=target))
        self.parts.append(data)
        self.length += len(data)
        return len(self.gltf.bufferViews) - 1

    def accessor(self, array: NDArray, *, kind: str, target: int | None = None,
                 bounds: bool = False, normalized: bool = False) -> int:
        array = np.ascontiguousarray(array)
        component = {np.dtype(np.float32): _FLOAT, np.dtype(np.uint32): _UINT,
                     np.dtype(np.uint16): pygltflib.UNSIGNED_SHORT}[array.dtype]
        view = self.view(array.tobytes(), target=target)
        flat = array.reshape(len(array), -1) if array.ndim > 1 else array.reshape(-1, 1)
        accessor = pygltflib.Accessor(bufferView=view, componentType=component, count=len(flat), type=kind,
                                      normalized=True if normalized else None)
        if bounds:
            # The validator checks min/max against the stored (float32) values exactly.
            accessor.min = [float(v) for v in flat.min(axis=0)]
            accessor.max = [float(v) for v in flat.max(axis=0)]
        self.gltf.accessors.append(accessor)
        return len(self.gltf.accessors) - 1

    def bytes(self) -> bytes:
        data = b"".join(self.parts)
        return data + b"\x00" * ((-len(data)) % 4)


def unit_normals(vertices: NDArray, faces: NDArray) -> NDArray[np.float64]:
    """(n, 3) unit vertex normals for every vertex, as glTF requires (ACCESSOR_VECTOR3_NON_UNIT).

    Area-weighted normals where they exist; a vertex whose faces are all degenerate (zero area, e.g.
    collapsed triangles of a registration over a scan hole) or that no face uses takes the mean
    normal of its edge neighbours (repeated outward over the mesh), and finally the mean normal of
    the whole mesh (or +z), so no NORMAL is ever a zero vector.
    """
    normals = geometry.vertex_normals(vertices, faces)
    valid = np.linalg.norm(normals, axis=1) > 0.5
    if valid.all():
        return normals
    n = len(normals)
    faces = np.asarray(faces, dtype=np.int64)
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    for _ in range(64):   # a hole's collapsed patch is a few rings wide
        missing = ~valid
        if not missing.any():
            break
        from_valid = edges[valid[edges[:, 0]] & missing[edges[:, 1]]]
        if not len(from_valid):
            break
        summed = np.stack([np.bincount(from_valid[:, 1], weights=normals[from_valid[:, 0], d], minlength=n)
                           for d in range(3)], axis=1)
        filled = geometry.normalize_rows(summed)
        newly = missing & (np.linalg.norm(filled, axis=1) > 0.5)
        normals[newly] = filled[newly]
        valid |= newly
    if not valid.all():
        fallback = geometry.normalize_rows(normals[valid].sum(axis=0, keepdims=True)) if valid.any() else None
        if fallback is None or np.linalg.norm(fallback) < 0.5:
            fallback = np.array([[0.0, 0.0, 1.0]])
        normals[~valid] = fallback
    return normals


def _check_animation(animation, target_count: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    times, weights = animation
    times = np.asarray(times, dtype=np.float64).ravel()
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim == 1 and target_count == 1:
        weights = weights[:, None]
    if target_count == 0:
        raise ValueError("animation needs at least one morph target")
    if weights.shape != (len(times), target_count):
        raise ValueError(f"animation weights must have shape ({len(times)}, {target_count}), got {weights.shape}")
    if len(times) < 1 or not (np.isfinite(times).all() and np.isfinite(weights).all()):
        raise ValueError("animation times and weights must be finite, with at least one keyframe")
    times32 = times.astype(np.float32)
    if times32[0] < 0 or np.any(np.diff(times32) <= 0):
        raise ValueError("animation times must be >= 0 and strictly increasing (in float32)")
    return times32, weights.astype(np.float32)


def write_glb(path: str | os.PathLike, *, vertices: ArrayLike, faces: ArrayLike, uv: ArrayLike | None = None,
              face_uv: ArrayLike | None = None, texture: ArrayLike | None = None,
              vertex_colors: ArrayLike | None = None, morph_targets: dict[str, ArrayLike] | None = None,
              animation: tuple[ArrayLike, ArrayLike] | None = None, name: str = "face",
              morph_normals: bool = True, animation_name: str = "expressions",
              extras: dict | None = None, rotation: tuple[ArrayLike, ArrayLike] | None = None) -> GlbInfo:
    """Write a textured face mesh with morph targets and a morph-weight animation as a .glb.

    Parameters
    ----------
    path : path-like
        Output file (.glb); written atomically (temporary file beside it, then ``os.replace``).
    vertices : (n, 3) float
        Base (neutral) positions in mm; stored in metres.
    faces : (m, 3) int
        Triangles indexing `vertices`, counter-clockwise seen from outside.
    uv : (n, 2) or (k, 2) float, optional
        Texture coordinates in [0, 1], v up. Per vertex when `face_uv` is None, else indexed by it.
    face_uv : (m, 3) int, optional
        UV index of each triangle corner; vertices with several UVs are split (see :func:`split_uv_seams`).
    texture : (h, w, 3) uint8, optional
        Base colour image (sRGB, row 0 at the top), embedded as PNG. Needs `uv`.
    vertex_colors : (n, 3) uint8, optional
        Per-vertex sRGB colours, stored as linear float COLOR_0. Not written when `texture` is given:
        glTF multiplies COLOR_0 with the texture, which would darken the scan twice.
    morph_targets : dict of str to (n, 3) float, optional
        Displacement of every input vertex in mm for each named target (e.g. ``{"joy": V_joy - V_0}``).
    animation : (times_s, weights), optional
        Keyframe times (k,) in seconds, strictly increasing, and morph weights (k, number of targets),
        interpolated LINEARly; targets follow the order of `morph_targets`.
    name : str
        Mesh and node name.
    morph_normals : bool
        Also store each target's normal deltas, so viewers relight the deformed face.
    animation_name : str
        Name of the animation clip.
    extras : dict, optional
        JSON-serialisable application data added to ``mesh.extras`` beside ``targetNames`` (e.g. the
        MPEG-4 writer's ``targetAmplitudes``).
    rotation : (times_s, quaternions), optional
        A head rotation track: keyframe times (r,) and unit quaternions (r, 4) ``x, y, z, w`` of the
        node about its origin, LINEAR (glTF slerps), in the same clip as `animation`.

    Returns
    -------
    GlbInfo
        Path, counts, target names and the input vertex behind every written vertex.
    """
    path = Path(path)
    vertices = as_points(vertices, name="vertices")
    n = len(vertices)
    faces = as_faces(faces, vertex_count=n)
    if len(faces) == 0:
        raise ValueError("faces must not be empty")
    targets = {str(k): as_points(v, name=f"morph target {k!r}", count=n) for k, v in (morph_targets or {}).items()}
    if texture is not None and uv is None:
        raise ValueError("texture needs uv")

    # ---- per-vertex indexing (split UV seams) ----------------------------------------------------
    source_vertex = np.arange(n, dtype=np.int64)
    out_faces = faces
    vertex_uv = None
    if uv is not None:
        if face_uv is not None:
            uv = as_points(uv, name="uv", dim=2)
            face_uv = as_faces(face_uv, vertex_count=len(uv), name="face_uv")
            if face_uv.shape != faces.shape:
                raise ValueError(f"face_uv must have shape {faces.shape}, got {face_uv.shape}")
            out_faces, source_vertex, source_uv = split_uv_seams(faces, face_uv)
            vertex_uv = uv[source_uv]
        else:
            vertex_uv = as_points(uv, name="uv", dim=2, count=n)
    elif face_uv is not None:
        raise ValueError("face_uv needs uv")

    base = vertices[source_vertex]
    # Normals from the unsplit mesh, so split seam vertices keep one shared normal (no lighting crease).
    base_normals = unit_normals(vertices, faces)
    out_vertex_count = len(base)

    gltf = pygltflib.GLTF2(asset=pygltflib.Asset(version="2.0", generator="facereg"))
    blob = _Blob(gltf)
    attributes = pygltflib.Attributes()
    positions = (base / MM_PER_M).astype(np.float32)
    attributes.POSITION = blob.accessor(positions, kind="VEC3", target=pygltflib.ARRAY_BUFFER, bounds=True)
    attributes.NORMAL = blob.accessor(base_normals[source_vertex].astype(np.float32), kind="VEC3",
                                      target=pygltflib.ARRAY_BUFFER)
    if vertex_uv is not None:
        texcoord = np.column_stack([vertex_uv[:, 0], 1.0 - vertex_uv[:, 1]]).astype(np.float32)
        attributes.TEXCOORD_0 = blob.accessor(texcoord, kind="VEC2", target=pygltflib.ARRAY_BUFFER)
    if vertex_colors is not None and texture is None:
        colors = np.asarray(vertex_colors)
        if colors.ndim != 2 or colors.shape[0] != n or colors.shape[1] < 3:
            raise ValueError(f"vertex_colors must have shape ({n}, 3), got {colors.shape}")
        linear = _srgb_to_linear(colors[:, :3])[source_vertex].astype(np.float32)
        attributes.COLOR_0 = blob.accessor(linear, kind="VEC3", target=pygltflib.ARRAY_BUFFER)
    index_dtype = np.uint16 if out_vertex_count < 65535 else np.uint32
    indices = blob.accessor(out_faces.ravel().astype(index_dtype), kind="SCALAR",
                            target=pygltflib.ELEMENT_ARRAY_BUFFER)

    morph_attributes = []
    for target_name, displacement in targets.items():
        target = pygltflib.Attributes()
        delta = (displacement[source_vertex] / MM_PER_M).astype(np.float32)
        target.POSITION = blob.accessor(delta, kind="VEC3", target=pygltflib.ARRAY_BUFFER, bounds=True)
        if morph_normals:
            moved = unit_normals(vertices + displacement, faces)
            target.NORMAL = blob.accessor((moved - base_normals)[source_vertex].astype(np.float32), kind="VEC3",
                                          target=pygltflib.ARRAY_BUFFER)
        # pygltflib serialises every Attributes field; morph targets may only hold the set ones.
        morph_attributes.append({k: v for k, v in target.__dict__.items() if v is not None})

    # ---- material ----------------------------------------------------------------------------------
    pbr = pygltflib.PbrMetallicRoughness(metallicFactor=0.0, roughnessFactor=0.7)
    if texture is not None:
        image = np.asarray(texture)
        if image.ndim == 2:
            image = np.repeat(image[:, :, None], 3, axis=2)
        if image.ndim != 3 or image.shape[2] < 3 or image.dtype != np.uint8:
            raise ValueError(f"texture must be (h, w, 3) uint8, got {image.shape} {image.dtype}")
        gltf.images.append(pygltflib.Image(bufferView=blob.view(png_bytes(image[:, :, :3])), mimeType="image/png"))
        gltf.samplers.append(pygltflib.Sampler(magFilter=pygltflib.LINEAR, minFilter=pygltflib.LINEAR_MIPMAP_LINEAR,
                                               wrapS=pygltflib.CLAMP_TO_EDGE, wrapT=pygltflib.CLAMP_TO_EDGE))
        gltf.textures.append(pygltflib.Texture(sampler=0, source=0))
        pbr.baseColorTexture = pygltflib.TextureInfo(index=0)
    elif vertex_colors is None:
        pbr.baseColorFactor = [0.8, 0.66, 0.58, 1.0]   # neutral skin tone for untextured faces
    gltf.materials.append(pygltflib.Material(name=f"{name}-material", pbrMetallicRoughness=pbr,
                                             doubleSided=True))   # scans are open surfaces

    primitive = pygltflib.Primitive(attributes=attributes, indices=indices, material=0,
                                    mode=pygltflib.TRIANGLES, targets=morph_attributes or None)
    mesh = pygltflib.Mesh(name=name, primitives=[primitive])
    if targets:
        mesh.weights = [0.0] * len(targets)
        mesh.extras = {**(extras or {}), "targetNames": list(targets)}
    elif extras:
        mesh.extras = dict(extras)
    gltf.meshes.append(mesh)
    gltf.nodes.append(pygltflib.Node(name=name, mesh=0))
    gltf.scenes.append(pygltflib.Scene(name=name, nodes=[0]))
    gltf.scene = 0

    samplers, channels = [], []
    if animation is not None:
        times, weights = _check_animation(animation, len(targets))
        time_accessor = blob.accessor(times, kind="SCALAR", bounds=True)
        weight_accessor = blob.accessor(weights.ravel(), kind="SCALAR")
        samplers.append(pygltflib.AnimationSampler(input=time_accessor, output=weight_accessor, interpolation="LINEAR"))
        channels.append(pygltflib.AnimationChannel(sampler=0, target=pygltflib.AnimationChannelTarget(
            node=0, path="weights")))
    if rotation is not None:
        rotation_times = np.asarray(rotation[0], dtype=np.float32).ravel()
        quaternions = np.asarray(rotation[1], dtype=np.float64).reshape(-1, 4)
        if len(quaternions) != len(rotation_times) or not len(rotation_times) or \
                not np.isfinite(quaternions).all() or np.any(np.diff(rotation_times) <= 0):
            raise ValueError("rotation needs increasing times and one finite quaternion per time")
        quaternions = quaternions / np.linalg.norm(quaternions, axis=1, keepdims=True)
        samplers.append(pygltflib.AnimationSampler(
            input=blob.accessor(rotation_times, kind="SCALAR", bounds=True),
            output=blob.accessor(quaternions.astype(np.float32), kind="VEC4"), interpolation="LINEAR"))
        channels.append(pygltflib.AnimationChannel(sampler=len(samplers) - 1, target=pygltflib.AnimationChannelTarget(
            node=0, path="rotation")))
    if samplers:
        gltf.animations.append(pygltflib.Animation(name=animation_name, samplers=samplers, channels=channels))

    binary = blob.bytes()
    gltf.buffers.append(pygltflib.Buffer(byteLength=len(binary)))
    gltf.set_binary_blob(binary)
    data = b"".join(gltf.save_to_bytes())
    atomic_write_bytes(path, data)
    return GlbInfo(path, out_vertex_count, len(out_faces), list(targets), source_vertex, len(data))


def _brief(exc: BaseException, size: int) -> str:
    """An exception's text on one line, at most `size` characters (for a one-line message)."""
    return " ".join(str(exc).split())[:size]


class _Malformed(Exception):
    """A glTF structure that contradicts itself (bad index, size or type); turned into InputFileError."""


def _read_accessor(gltf: pygltflib.GLTF2, blob: bytes, index: int, *, count: int | None = None,
                   width: int | None = None) -> NDArray:
    """Accessor `index` as an array, checked against the binary chunk before anything is allocated."""
    if not isinstance(index, int) or not 0 <= index < len(gltf.accessors or []):
        raise _Malformed(f"accessor {index!r} does not exist")
    accessor = gltf.accessors[index]
    if accessor.type not in _TYPE_WIDTH or accessor.componentType not in _COMPONENT_DTYPES:
        raise _Malformed(f"accessor {index} has an unknown type {accessor.type!r}/{accessor.componentType!r}")
    accessor_width = _TYPE_WIDTH[accessor.type]
    dtype = np.dtype(_COMPONENT_DTYPES[accessor.componentType])
    n = accessor.count
    if not isinstance(n, int) or n < 0 or (count is not None and n != count) \
            or (width is not None and accessor_width != width):
        raise _Malformed(f"accessor {index} holds {n!r} x {accessor.type} values where "
                         f"{count if count is not None else 'some'} x {width or '?'} are expected")
    if accessor.bufferView is None:       # all zeros by the spec (sparse accessors are not written here)
        if n * accessor_width > len(blob) + 4096:   # no data behind it: bound it by the file size
            raise _Malformed(f"accessor {index} declares {n} values without data")
        return np.zeros((n, accessor_width), dtype=dtype).squeeze(axis=1) if accessor_width == 1 \
            else np.zeros((n, accessor_width), dtype=dtype)
    views = gltf.bufferViews or []
    if not isinstance(accessor.bufferView, int) or not 0 <= accessor.bufferView < len(views):
        raise _Malformed(f"accessor {index} names buffer view {accessor.bufferView!r}, which does not exist")
    view = views[accessor.bufferView]
    offsets = (view.byteOffset or 0, accessor.byteOffset or 0, view.byteStride or 0, view.byteLength or 0)
    if not all(isinstance(x, int) and x >= 0 for x in offsets):
        raise _Malformed(f"buffer view {accessor.bufferView} has a negative or non-integer offset or size")
    start = offsets[0] + offsets[1]
    element = accessor_width * dtype.itemsize
    stride = offsets[2] or element
    if n == 0:
        return np.zeros((0,) if accessor_width == 1 else (0, accessor_width), dtype=dtype)
    length = stride * (n - 1) + element
    if stride < element or start + length > len(blob) or offsets[1] + length > offsets[3]:
        raise _Malformed(f"accessor {index} reaches past the end of its data (truncated file?)")
    raw = np.frombuffer(blob, dtype=np.uint8, count=length, offset=start)
    rows = np.lib.stride_tricks.as_strided(raw, shape=(n, element), strides=(stride, 1))
    array = np.ascontiguousarray(rows).view(dtype).reshape(n, accessor_width)
    if accessor.normalized:
        array = array.astype(np.float64) / np.iinfo(dtype).max
    if dtype.kind == "f" and not np.isfinite(array).all():
        raise _Malformed(f"accessor {index} holds NaN or infinite values")
    return array[:, 0] if accessor_width == 1 else array


def read_glb_morphs(path: str | os.PathLike) -> GlbMorphs:
    """Read the first mesh of a .glb: base vertices (mm), faces, morph targets and the first animation.

    Parameters
    ----------
    path : path-like
        A binary glTF file, e.g. one written by :func:`write_glb`.

    Returns
    -------
    GlbMorphs
        Positions and displacements converted back to mm; UVs with v up; animation weights of the
        channel that drives the mesh node's morph weights (None when there is none).

    Raises
    ------
    InputFileError
        When the file is missing, is not a GLB, holds no triangle mesh, or is corrupt (an index,
        size or value that contradicts the rest of the file), with a one-line message.
    """
    path = Path(path)
    try:
        gltf = pygltflib.GLTF2.load_binary(str(path))
    except FileNotFoundError:
        raise InputFileError("file not found", path=path) from None
    except Exception as exc:   # pygltflib raises bare Exceptions/struct errors on corrupt data
        raise InputFileError(f"not a readable binary glTF ({_brief(exc, 200)}); write it with facereg export",
                             path=path) from None
    try:
        return _glb_morphs(gltf, path)
    except _Malformed as exc:
        raise InputFileError(f"corrupt glTF: {exc}; re-export the file", path=path) from None
    except (AttributeError, IndexError, KeyError, TypeError, ValueError, OverflowError) as exc:
        # pygltflib does not type-check the JSON chunk: any field may hold any JSON value.
        raise InputFileError(f"corrupt glTF structure ({exc.__class__.__name__}: {_brief(exc, 120)}); "
                             "re-export the file", path=path) from None


def _glb_morphs(gltf: pygltflib.GLTF2, path: Path) -> GlbMorphs:
    if gltf is None or not gltf.meshes or not gltf.meshes[0].primitives:
        raise InputFileError("no mesh in the glTF file", path=path)
    blob = gltf.binary_blob() or b""
    primitive = gltf.meshes[0].primitives[0]
    if primitive.mode not in (None, pygltflib.TRIANGLES) or primitive.indices is None:
        raise InputFileError("first primitive is not an indexed triangle list", path=path)
    vertices = _read_accessor(gltf, blob, primitive.attributes.POSITION, width=3).astype(np.float64) * MM_PER_M
    n = len(vertices)
    indices = _read_accessor(gltf, blob, primitive.indices)
    if indices.ndim != 1 or len(indices) % 3 or not len(indices) or indices.dtype.kind != "u":
        raise _Malformed("the triangle indices are not a non-empty list of unsigned integer triples")
    faces = indices.astype(np.int64).reshape(-1, 3)
    if not n or faces.max() >= n:
        raise _Malformed(f"a triangle refers to vertex {int(faces.max())}, but the mesh has {n}")
    normals = (_read_accessor(gltf, blob, primitive.attributes.NORMAL, count=n, width=3).astype(np.float64)
               if primitive.attributes.NORMAL is not None else None)
    uv = None
    if primitive.attributes.TEXCOORD_0 is not None:
        texcoord = _read_accessor(gltf, blob, primitive.attributes.TEXCOORD_0, count=n, width=2).astype(np.float64)
        uv = np.column_stack([texcoord[:, 0], 1.0 - texcoord[:, 1]])
    targets = primitive.targets or []
    if len(targets) * n * 3 * 8 > 8 * 2**30:
        raise _Malformed(f"{len(targets)} morph targets of {n} vertices do not fit in memory")
    displacements = np.zeros((len(targets), n, 3))
    for i, target in enumerate(targets):
        position = target.get("POSITION") if isinstance(target, dict) else getattr(target, "POSITION", None)
        if position is not None:
            displacements[i] = _read_accessor(gltf, blob, position, count=n, width=3).astype(np.float64) * MM_PER_M
    extras = gltf.meshes[0].extras or {}
    names = list(extras.get("targetNames", [])) if isinstance(extras, dict) else []
    if len(names) != len(targets) or not all(isinstance(name, str) for name in names):
        names = [f"target_{i}" for i in range(len(targets))]

    texture = None
    material = gltf.materials[primitive.material] if primitive.material is not None and gltf.materials else None
    color_texture = material.pbrMetallicRoughness.baseColorTexture if material and material.pbrMetallicRoughness else None
    if color_texture is not None:
        image = gltf.images[gltf.textures[color_texture.index].source]
        if image.bufferView is not None:
            view = gltf.bufferViews[image.bufferView]
            start = view.byteOffset or 0
            png = blob[start:start + view.byteLength]
            texture = decode_image(png, path=path)

    times = weights = None
    node_index = next((i for i, node in enumerate(gltf.nodes) if node.mesh == 0), None)
    for animation in gltf.animations:
        for channel in animation.channels:
            if channel.target.path == "weights" and channel.target.node == node_index:
                sampler = animation.samplers[channel.sampler]
                times = _read_accessor(gltf, blob, sampler.input).astype(np.float64).ravel()
                values = _read_accessor(gltf, blob, sampler.output).astype(np.float64).ravel()
                if len(values) != len(times) * len(targets) or np.any(np.diff(times) < 0):
                    raise _Malformed(f"the animation has {len(values)} weights for {len(times)} keyframes "
                                     f"of {len(targets)} morph targets, or its times decrease")
                weights = values.reshape(len(times), len(targets))
                break
        if times is not None:
            break
    return GlbMorphs(vertices, faces, names, displacements, times, weights, uv, texture, normals)
