"""One person's registered expressions, from a registered dataset or plain OBJ files, and their motion.

:func:`person_from_dataset` reads a registered-dataset folder
(:func:`facereg.registration.dataset.open_registered`); :func:`person_from_files` reads registered
meshes given as files (facereg's OBJ reader keeps the vertex order), with the registration sidecar
``<stem>.reg.npz`` beside each file when there is one
(:func:`facereg.registration.dataset.sidecar_path`) for the vertex status flags.
:func:`person_motion` turns either into displacement matrices ``M^k = V_k - V_0``: each expression
aligned rigidly to the neutral on the stable region with unreliable vertices weighted 0
(fallback ones lower), and the displacements of vertices off the scan in the expression or the
neutral filled harmonically from their reliable neighbours (:mod:`facereg.animation.reliability`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.animation.align import RigidFit, align_expressions
from facereg.animation.reliability import HarmonicFill, fill_unreliable, reliable_vertices, vertex_weights
from facereg.errors import DatasetError, InputFileError
from facereg.io import load_mesh
from facereg.mesh import FaceMesh
from facereg.registration.dataset import RegisteredDataset, open_registered, sidecar_path

NEUTRAL = "neutral"


class PersonExpressions(NamedTuple):
    """A person's registered neutral and expressions as read (each expression in its own head pose)."""

    neutral: FaceMesh                            # with UVs and texture when the files have them
    names: list[str]                             # expression names (morph target names)
    vertices: NDArray[np.float64]                # (k, n, 3) mm
    neutral_status: NDArray[np.uint8] | None     # (n,) registration flags, None when unknown
    statuses: list[NDArray[np.uint8] | None]     # one per expression


class PersonMotion(NamedTuple):
    """Displacements of a person's expressions from the neutral, in the neutral's frame."""

    neutral: NDArray[np.float64]                 # (n, 3) mm
    names: list[str]
    displacements: NDArray[np.float64]           # (k, n, 3) mm, unreliable vertices filled
    reliable: NDArray[np.bool_] | None           # (k, n) measured displacements; None if no status known
    mask: NDArray[np.float64]                    # (n,) stable-region prior used by the alignment
    weights: NDArray[np.float64] | None          # (n,) reliability of the neutral's vertices, None if unknown
    fits: list[RigidFit]


# ----- reading ----------------------------------------------------------------------------------------
def _dataset(registered: RegisteredDataset | str | os.PathLike) -> RegisteredDataset:
    return registered if isinstance(registered, RegisteredDataset) else open_registered(registered)


def dataset_status(dataset: RegisteredDataset, subject: str, expression: str) -> NDArray[np.uint8] | None:
    """Status flags of one registration from its sidecar, None when the sidecar is missing."""
    try:
        return np.asarray(dataset.status(subject, expression), dtype=np.uint8)
    except DatasetError:
        return None


def person_from_dataset(registered: RegisteredDataset | str | os.PathLike, person: str, *,
                        expressions: Sequence[str] | None = None) -> PersonExpressions:
    """Read `person`'s neutral and `expressions` (default: all they have) from a registered dataset.

    Raises
    ------
    DatasetError
        Unknown person, no neutral, or an expression the person does not have.
    """
    dataset = _dataset(registered)
    available = dataset.subject_expressions(person)
    if NEUTRAL not in available:
        raise DatasetError(f"{person} has no registered neutral; register {person}/neutral first",
                           path=dataset.root / person)
    names = [e for e in available if e != NEUTRAL] if expressions is None else list(expressions)
    missing = [e for e in names if e not in available]
    if missing:
        raise DatasetError(f"{person} has no registered {', '.join(map(repr, missing))}; it has "
                           f"{', '.join(available)}", path=dataset.root / person)
    neutral = dataset.mesh(person, NEUTRAL)
    stack = np.stack([dataset.vertices(person, e) for e in names]) if names else \
        np.zeros((0, neutral.vertex_count, 3))
    return PersonExpressions(neutral, names, stack, dataset_status(dataset, person, NEUTRAL),
                             [dataset_status(dataset, person, e) for e in names])


def load_registered_mesh(path: str | os.PathLike, *, unit: str | None = None) -> FaceMesh:
    """A registered mesh from a plain OBJ (vertex order kept by facereg's reader) or PLY."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        raise InputFileError("a bare .npy has no faces; pass the registered .obj or the dataset folder",
                             path=path)
    return load_mesh(path, unit=unit)


def read_status(mesh_path: str | os.PathLike, vertex_count: int) -> NDArray[np.uint8] | None:
    """Status flags from the sidecar ``<stem>.reg.npz`` beside a registered mesh, None if absent.

    Raises InputFileError when the sidecar is unreadable or belongs to another topology.
    """
    side = sidecar_path(mesh_path)
    if not side.is_file():
        return None
    try:
        with np.load(side, allow_pickle=False) as arrays:
            status = np.asarray(arrays["status"], dtype=np.uint8)
    except (OSError, ValueError, KeyError) as exc:
        raise InputFileError(f"cannot read the registration sidecar ({exc}); delete it or register again",
                             path=side) from None
    if status.shape != (vertex_count,):
        raise InputFileError(f"sidecar has {status.size} status flags for a mesh of {vertex_count} vertices; "
                             "it belongs to another registration", path=side)
    return status


def check_same_topology(meshes: dict[str, FaceMesh]) -> None:
    """DatasetError naming the first mesh whose vertex count or faces differ from the first one's."""
    items = list(meshes.items())
    name0, first = items[0]
    for name, mesh in items[1:]:
        if mesh.vertex_count != first.vertex_count or mesh.faces.shape != first.faces.shape or \
                not np.array_equal(mesh.faces, first.faces):
            raise DatasetError(f"not in the same registered topology as {name0} "
                               f"({mesh.vertex_count} vs {first.vertex_count} vertices); register both "
                               "with the same base model and levels", path=name)


def person_from_files(neutral: str | os.PathLike, expressions: Sequence[str | os.PathLike], *,
                      unit: str | None = None) -> PersonExpressions:
    """Read a registered neutral and expressions given as mesh files (names: the files' stems).

    Raises
    ------
    InputFileError
        A file is missing or unreadable, or two expressions have the same file name.
    DatasetError
        The meshes are not in one registered topology.
    """
    paths = [Path(p) for p in expressions]
    names = [p.stem for p in paths]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise InputFileError(f"several sources are named {duplicates[0]!r}; morph targets need distinct "
                             "file names", path=paths[names.index(duplicates[0])])
    meshes = {str(neutral): load_registered_mesh(neutral, unit=unit)}
    meshes.update({str(p): load_registered_mesh(p, unit=unit) for p in paths})
    check_same_topology(meshes)
    neutral_mesh = meshes[str(neutral)]
    n = neutral_mesh.vertex_count
    stack = np.stack([meshes[str(p)].vertices for p in paths]) if paths else np.zeros((0, n, 3))
    return PersonExpressions(neutral_mesh, names, stack, read_status(neutral, n), [read_status(p, n) for p in paths])


# ----- motion -------------------------------------------------------------------------------------------
def person_motion(person: PersonExpressions, *, mask: ArrayLike | None = None, fill: bool = True,
                  filler: HarmonicFill | None = None, fallback_weight: float | None = None) -> PersonMotion:
    """Aligned, reliability-weighted, filled displacement matrices of a person's expressions.

    Parameters
    ----------
    person : PersonExpressions
    mask : (n,) bool or float, optional
        Stable-region prior of the alignment; default from vertex motion statistics
        (:func:`~facereg.animation.align.stable_vertex_mask`, unreliable vertices excluded).
    fill : bool
        Replace displacements of vertices off the scan (OUTSIDE in the expression or the neutral)
        by the harmonic fill of the reliable ones. False keeps them as measured (for comparisons).
    filler : HarmonicFill, optional
        Reuse factorisations across people of one topology.
    fallback_weight : float, optional
        Alignment weight of FALLBACK vertices (default
        :data:`~facereg.animation.reliability.FALLBACK_WEIGHT`).
    """
    neutral = np.asarray(person.neutral.vertices, dtype=np.float64)
    faces = person.neutral.faces
    k, n = len(person.names), len(neutral)
    options = {} if fallback_weight is None else {"fallback_weight": fallback_weight}
    known = person.neutral_status is not None or any(s is not None for s in person.statuses)
    if known:
        weights = np.ones((k, n))
        reliable = np.ones((k, n), dtype=bool)
        for row, status in enumerate(person.statuses):
            if person.neutral_status is not None or status is not None:
                weights[row] = vertex_weights(person.neutral_status, status, **options)
                reliable[row] = reliable_vertices(person.neutral_status, status)
    else:
        weights = reliable = None
    neutral_weights = vertex_weights(person.neutral_status, **options)
    if k == 0:
        prior = np.ones(n) if mask is None else np.asarray(mask, dtype=np.float64)
        return PersonMotion(neutral, [], np.zeros((0, n, 3)), reliable, prior, neutral_weights, [])
    aligned = align_expressions(neutral, person.vertices, mask=mask, weights=weights)
    displacements = aligned.vertices - neutral[None]
    if fill and reliable is not None:
        displacements = fill_unreliable(displacements, faces, reliable, filler=filler)
    return PersonMotion(neutral, list(person.names), displacements, reliable, aligned.mask, neutral_weights,
                        aligned.fits)


__all__ = ["NEUTRAL", "PersonExpressions", "PersonMotion", "check_same_topology", "dataset_status",
           "load_registered_mesh", "person_from_dataset", "person_from_files", "person_motion", "read_status"]
