"""Reading registered meshes for animation: a registered-dataset folder or plain OBJ files.

Registered-dataset folder (contract of issue 5): ``DIR/topology.npz`` (``faces`` and the Topology
arrays), ``DIR/<subject>/<expr>.npy`` ((n, 3) float64 mm), ``DIR/<subject>/<expr>.obj`` (the same
mesh with its texture, for users) and ``DIR/manifest.json``. Only the files are relied on, so this
reader works whether or not :mod:`facereg.registration` is importable.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from facereg.errors import DatasetError, InputFileError, MeshQualityError
from facereg.io import load_mesh
from facereg.mesh import FaceMesh

#: Order of the synthetic database's expressions; others follow alphabetically.
EXPRESSION_ORDER = ("neutral", "joy", "sadness", "surprise", "anger", "disgust", "fear")
NEUTRAL = "neutral"


def _expression_key(name: str) -> tuple[int, str]:
    return (EXPRESSION_ORDER.index(name) if name in EXPRESSION_ORDER else len(EXPRESSION_ORDER), name)


@dataclass(frozen=True, eq=False)
class RegisteredSet:
    """A registered-dataset folder: every mesh shares `faces`; vertex i is the same facial point."""

    root: Path
    faces: NDArray[np.int64]
    topology: dict = field(repr=False)
    subjects: tuple[str, ...] = ()

    @property
    def vertex_count(self) -> int:
        return int(self.faces.max()) + 1 if self.faces.size else 0

    def expressions(self, subject: str) -> list[str]:
        """Expression names of `subject` (neutral first, then the database order, then A-Z)."""
        folder = self._subject_dir(subject)
        return sorted((p.stem for p in folder.glob("*.npy")), key=_expression_key)

    def _subject_dir(self, subject: str) -> Path:
        if subject not in self.subjects:
            raise DatasetError(f"no person {subject!r} in the registered dataset; it has "
                               f"{', '.join(self.subjects) or 'none'}", path=self.root)
        return self.root / subject

    def vertices(self, subject: str, expression: str) -> NDArray[np.float64]:
        """(n, 3) mm registered vertices of one scan."""
        path = self._subject_dir(subject) / f"{expression}.npy"
        if not path.is_file():
            raise DatasetError(f"{subject} has no registered {expression!r}; it has "
                               f"{', '.join(self.expressions(subject))}", path=path)
        try:
            vertices = np.load(path, allow_pickle=False).astype(np.float64)
        except (OSError, ValueError) as exc:
            raise InputFileError(f"cannot read registered vertices ({exc})", path=path) from None
        if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < self.vertex_count:
            raise DatasetError(f"registered vertices have shape {vertices.shape}, expected "
                               f"({self.vertex_count}, 3) for topology.npz; register again", path=path)
        if not np.isfinite(vertices).all():
            raise MeshQualityError("registered vertices contain NaN or infinite values", path=path)
        return vertices

    def mesh(self, subject: str, expression: str) -> FaceMesh:
        """The scan as a FaceMesh: .npy positions, UVs and texture from the .obj beside it if any."""
        vertices = self.vertices(subject, expression)
        obj = self.root / subject / f"{expression}.obj"
        if obj.is_file():
            textured = load_mesh(obj, unit="mm")
            if textured.vertex_count == len(vertices) and len(textured.faces) == len(self.faces):
                return textured.with_vertices(vertices)
        return FaceMesh(vertices, self.faces, name=f"{subject}/{expression}")


def open_registered_set(path: str | os.PathLike) -> RegisteredSet:
    """Open a registered-dataset folder (see the module docstring); DatasetError if it is not one."""
    root = Path(path)
    topology_path = root / "topology.npz"
    if not topology_path.is_file():
        raise DatasetError("not a registered dataset (no topology.npz); run `facereg register` on the "
                           "scan database first", path=root)
    try:
        with np.load(topology_path, allow_pickle=False) as data:
            topology = {key: data[key] for key in data.files}
    except (OSError, ValueError) as exc:
        raise InputFileError(f"cannot read topology.npz ({exc})", path=topology_path) from None
    if "faces" not in topology:
        raise DatasetError("topology.npz has no 'faces' array", path=topology_path)
    faces = np.asarray(topology["faces"], dtype=np.int64)
    subjects = tuple(sorted(p.name for p in root.iterdir() if p.is_dir() and any(p.glob("*.npy"))))
    if not subjects:
        raise DatasetError("registered dataset has no <person>/<expression>.npy files", path=root)
    return RegisteredSet(root, faces, topology, subjects)


def load_registered_mesh(path: str | os.PathLike, *, unit: str | None = None) -> FaceMesh:
    """A registered mesh from a plain OBJ (vertex order kept by facereg's reader) or a .npy array."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        raise InputFileError("a bare .npy has no faces; pass the registered .obj or the dataset folder",
                             path=path)
    return load_mesh(path, unit=unit)


def check_same_topology(meshes: dict[str, FaceMesh]) -> None:
    """DatasetError naming the first mesh whose vertex count or faces differ from the first one's."""
    items = list(meshes.items())
    name0, first = items[0]
    for name, mesh in items[1:]:
        if mesh.vertex_count != first.vertex_count or mesh.faces.shape != first.faces.shape or \
                not np.array_equal(mesh.faces, first.faces):
            raise DatasetError(f"{name} is not in the same registered topology as {name0} "
                               f"({mesh.vertex_count} vs {first.vertex_count} vertices); register both "
                               "with the same base model and levels", path=name)
