"""Work on a mesh done once: derived arrays memoised per mesh, a model's kept on disk too.

Landmarking one scan recomputes what depends only on the model and its landmarks (the model's
face region and its samples, its nose plane, the closest surface points of its landmarks, the
curvature at them, normals...) and, once per alignment hypothesis, what depends only on the
input (its thinned samples). :func:`memoised` keeps such a value per mesh object for the life of
the mesh (a weak reference: nothing outlives it), under a key naming what it depends on besides
the mesh (parameters, :func:`landmarks_key`).

:func:`load_model` reads a model mesh once per machine: the mesh's arrays and its memoised
values are stored in ``<cache>/models/`` (:func:`facereg.paths.cache_dir`) under a hash of the
mesh file's content (and, for an OBJ, its material and texture files'), the unit asked for and
:data:`MODEL_CACHE_VERSION`; :func:`save_model` (called at the end of
:func:`facereg.landmarks.match.match_landmarks`) writes the values computed since. A second
`facereg landmark` with the same model then skips reading the PLY/OBJ (trimesh's import and
parse), building the model's AABB tree and every model-side computation. Values come back bit
for bit (``.npz``), so a run with a cached model finds exactly what it finds without. Writes are
atomic (temporary file, then rename); an unreadable entry is rebuilt silently; a cache folder that
cannot be written is ignored. Deleting the folder is always safe.

Measured (90k-vertex textured scan, the menpo3d template as the model, load 10-12, so CPU seconds):
reading model + scan 1.05 -> 0.43 CPU s with the entry (the template's PLY alone ~0.66 s, most of
it trimesh's import), the landmark file's surface check without the model's AABB tree; the entry
is ~10 MB (mesh arrays, normals and nine memoised values) and is written once per model content.

A model that did not see some of its landmarks is matched as its symmetric completion
(:func:`facereg.landmarks.symmetry.complete_by_symmetry`), a new mesh: :func:`derived_model`
keeps it, with its own memoised values, in an entry beside the model's
(``<model entry>.sym-<landmarks>.npz``), written by the same :func:`save_model`. Without it
every run with such a model (most scans of the synthetic databases used as models) rebuilt the
completion and every model-side value (its AABB tree, face crop and curvature, samples, nose
plane): measured 0.3-0.6 CPU s per `facereg landmark` call on the 40-50k-vertex quick widened
scans as models.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import weakref
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np

from facereg.mesh import ClosestPoints, FaceMesh

#: Part of every key: raise it when a memoised computation (or the mesh readers) changes.
MODEL_CACHE_VERSION = 1

_MESH_FIELDS = ("vertices", "faces", "uv", "face_uv", "texture", "vertex_colors")
_MESH_META = ("colors_are_false", "source_unit", "texture_name")
_PROPERTIES = ("face_normals", "vertex_normals", "face_areas")   # FaceMesh cached properties kept on disk
_CACHED_SUFFIXES = (".obj", ".ply", ".stl", ".glb")   # self-contained files (.gltf may name other files)


class _Store:
    """Memoised values of one mesh; `path` (and `dirty`) when it is a model kept on disk."""

    def __init__(self):
        self.values: dict[str, object] = {}
        self.dirty = False
        self.path: Path | None = None
        self.derived: dict[str, FaceMesh] = {}   # models made from this one, by key (kept on disk beside it)


_STORES: "weakref.WeakKeyDictionary[FaceMesh, _Store]" = weakref.WeakKeyDictionary()


def _store(mesh: FaceMesh) -> _Store:
    store = _STORES.get(mesh)
    if store is None:
        store = _STORES[mesh] = _Store()
    return store


def memoised(mesh: FaceMesh, key: str, compute: Callable[[], object]):
    """``compute()`` for `mesh` and `key`, computed once per mesh object.

    `key` must name everything the value depends on besides the mesh's arrays. Values are arrays,
    tuples of arrays or floats; arrays are returned read-only (shared by every caller).
    """
    store = _store(mesh)
    try:
        return store.values[key]
    except KeyError:
        pass
    value = compute()
    for array in (value if isinstance(value, tuple) else (value,)):
        if isinstance(array, np.ndarray):
            array.flags.writeable = False
    store.values[key] = value
    store.dirty = True
    return value


def landmarks_key(landmarks) -> str:
    """A short digest of landmark names and positions (part of a memo key)."""
    digest = hashlib.blake2b(digest_size=8)
    digest.update("\n".join(getattr(landmarks, "names", ())).encode())
    digest.update(np.ascontiguousarray(np.asarray(landmarks.positions, dtype=np.float64)).tobytes())
    return digest.hexdigest()


def points_key(points) -> str:
    """A short digest of a (k, 3) float array (part of a memo key)."""
    array = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    return hashlib.blake2b(array.tobytes() + str(array.shape).encode(), digest_size=8).hexdigest()


class _ModelMesh(FaceMesh):
    """A FaceMesh whose closest-point queries are memoised (a model's landmark positions are
    queried in every run: with the answers on disk its AABB tree is never built)."""

    def closest_points(self, points) -> ClosestPoints:
        query = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
        return ClosestPoints(*memoised(self, f"closest:{points_key(query)}",
                                       lambda: tuple(FaceMesh.closest_points(self, query))))

    def with_vertices(self, vertices) -> FaceMesh:   # (and transformed): a moved copy is a plain FaceMesh
        return FaceMesh(**{f: getattr(self, f) for f in (*_MESH_FIELDS, *_MESH_META, "name")} | {"vertices": vertices})


def _file_digest(path: Path, unit: str | None) -> str:
    digest = hashlib.blake2b(digest_size=16)
    digest.update(f"facereg-model-v{MODEL_CACHE_VERSION}:{path.suffix.lower()}:{unit!r}".encode())
    data = path.read_bytes()
    digest.update(data)
    if path.suffix.lower() == ".obj":   # the texture comes from the material file's map_Kd
        from facereg.io.obj import _mtllibs, _texture_path

        for name in _mtllibs(data):
            mtl = path.parent / name
            digest.update(b"|mtl" + (mtl.read_bytes() if mtl.is_file() else b"-"))
        try:
            image = _texture_path(data, path=path)
        except Exception:   # noqa: BLE001 - a broken material: the reader itself will say so
            image = None
        digest.update(b"|tex" + (image.read_bytes() if image is not None and image.is_file() else b"-"))
    return digest.hexdigest()


def model_cache_dir() -> Path:
    """``<cache>/models``: where the entries live."""
    from facereg.paths import cache_dir

    return cache_dir() / "models"


def load_model(path: Path | str, *, unit: str | None = None) -> FaceMesh:
    """The model mesh in `path` (as :func:`facereg.io.load_mesh` reads it), from the model cache
    when an entry for this content exists, with the values memoised by earlier runs."""
    from facereg.io import load_mesh

    path = Path(path)
    if path.suffix.lower() not in _CACHED_SUFFIXES or not path.is_file():
        return load_mesh(path, unit=unit)
    try:
        entry = model_cache_dir() / f"{_file_digest(path, unit)}.npz"
    except OSError:
        return load_mesh(path, unit=unit)
    mesh = _read_entry(entry, name=str(path))
    if mesh is None:
        plain = load_mesh(path, unit=unit)
        mesh = _ModelMesh(**{f: getattr(plain, f) for f in (*_MESH_FIELDS, *_MESH_META, "name")})
        _store(mesh).dirty = True
    _store(mesh).path = entry
    return mesh


def derived_model(mesh: FaceMesh, key: str, compute: Callable[[], FaceMesh]) -> FaceMesh:
    """``compute()``, a mesh made from the model `mesh` alone (e.g. its symmetric completion,
    :func:`facereg.landmarks.symmetry.complete_by_symmetry`), kept on disk beside `mesh`'s entry
    as a model of its own: read from there (with its memoised values) when an entry exists, else
    computed; :func:`save_model` of `mesh` writes it. `key` must name everything the mesh depends
    on besides `mesh` (parameters, :func:`points_key` of landmarks); raise
    :data:`MODEL_CACHE_VERSION` when `compute` changes. A `mesh` not from :func:`load_model`, or
    a `compute` returning `mesh` itself, is plain ``compute()``. Once made or read, the derived
    model is kept with `mesh` for its life: a process that matches many scans against one model
    (a `facereg batch` worker) makes it once."""
    store = _STORES.get(mesh)
    if store is None or store.path is None:
        return compute()
    if key in store.derived:     # made (or read) earlier in this process: a model kept in memory
        return store.derived[key]
    entry = store.path.with_name(f"{store.path.stem}.{key}.npz")
    derived = _read_entry(entry, name=mesh.name)
    if derived is None:
        plain = compute()
        if plain is mesh:
            return mesh
        derived = _ModelMesh(**{f: getattr(plain, f) for f in (*_MESH_FIELDS, *_MESH_META, "name")})
        derived.__dict__.update({p: plain.__dict__[p] for p in _PROPERTIES if p in plain.__dict__})
        _store(derived).dirty = True
    _store(derived).path = entry
    store.derived[key] = derived
    return derived


def _read_entry(entry: Path, *, name: str) -> FaceMesh | None:
    try:
        with np.load(entry, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError):
        return None
    try:
        meta = json.loads(bytes(arrays.pop("meta")).decode())
        fields = {f: arrays.pop(f"mesh:{f}", None) for f in _MESH_FIELDS}
        mesh = _ModelMesh(**fields, **{m: meta[m] for m in _MESH_META}, name=name)
    except (KeyError, ValueError, TypeError):
        return None
    for prop in _PROPERTIES:
        if f"prop:{prop}" in arrays:
            value = arrays.pop(f"prop:{prop}")
            value.flags.writeable = False
            mesh.__dict__[prop] = value   # a cached_property's slot: as if computed
    values: dict[str, object] = {}
    for key in sorted(arrays):
        value = arrays[key]
        value.flags.writeable = False
        base, _, part = key.rpartition("#")
        if base and part.isdigit():   # a tuple's member
            values.setdefault(base, []).append(value)
        else:
            values[key] = value
    store = _store(mesh)
    store.values = {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}
    return mesh


def save_model(mesh: FaceMesh) -> None:
    """Write `mesh`'s memoised values to its model cache entry when some are new (meshes not
    from :func:`load_model` are left alone); silent when the cache cannot be written."""
    store = _STORES.get(mesh)
    if store is None or store.path is None:
        return
    for derived in store.derived.values():
        save_model(derived)
    if not store.dirty:
        return
    arrays: dict[str, np.ndarray] = {}
    meta = {m: getattr(mesh, m) for m in _MESH_META}
    arrays["meta"] = np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)
    for f in _MESH_FIELDS:
        if getattr(mesh, f) is not None:
            arrays[f"mesh:{f}"] = getattr(mesh, f)
    for prop in _PROPERTIES:
        if prop in mesh.__dict__:
            arrays[f"prop:{prop}"] = mesh.__dict__[prop]
    for key, value in store.values.items():
        if isinstance(value, tuple):
            for i, member in enumerate(value):   # zero-padded: sorted order is tuple order
                arrays[f"{key}#{i:03d}"] = np.asarray(member)
        else:
            arrays[key] = np.asarray(value)
    try:
        store.path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(prefix=".tmp-", suffix=".npz", dir=store.path.parent)
        try:
            with os.fdopen(handle, "wb") as out:
                np.savez(out, **arrays)
            os.replace(temporary, store.path)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise
    except OSError:
        return
    store.dirty = False
