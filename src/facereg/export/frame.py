"""The canonical head frame of exports: +y up, looking +z, origin between the eyes.

A scan (and so its registration) stays in the scanner's camera frame and the head's pose, so a GLB
written as is opens off-centre and tilted in Blender or three.js (z about -0.63 m for the synthetic
scans). The exporters therefore move the face rigidly into the head frame the MPEG-4 module uses
(:func:`facereg.mpeg4.face.mpeg4_frame`: the rotation of the landmarks' fit onto an upright schematic
face, +x the face's own left, origin at the midpoint of the eye centroids); ``--frame scan`` keeps
the scan's frame. The transform is rigid (no scale): sizes stay millimetres (metres in glTF).

The landmarks of a registered face are its first base vertices: the ibug68 base starts with the 68
iBUG points, the facereg48 base with its 48 (:data:`facereg.schemes.FACEREG48_IBUG`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg import geometry
from facereg.errors import FaceRegError, LandmarkFitError
from facereg.schemes import FACEREG48_IBUG, schematic_ibug68_3d_mm

FRAMES = ("head", "scan")
#: iBUG-68 indices of the first vertices of a registered face, per base model.
_BASE_IBUG = {"ibug68": tuple(range(68)), "facereg48": FACEREG48_IBUG}


def head_frame(landmarks: ArrayLike, ibug_indices: ArrayLike | None = None) -> NDArray[np.float64]:
    """(4, 4) rigid transform from a face's frame to the head frame (+y up, +z forward, mm).

    Parameters
    ----------
    landmarks : (k, 3) float
        iBUG-68 landmarks in mm, or a subset of them (`ibug_indices`) holding both eyes (36-47).
    ibug_indices : (k,) int, optional
        iBUG index of each row (default ``range(68)``).
    """
    points = np.asarray(landmarks, dtype=np.float64)
    indices = np.arange(68) if ibug_indices is None else np.asarray(ibug_indices, dtype=np.int64)
    if points.shape != (len(indices), 3) or not np.isfinite(points).all():
        raise ValueError(f"landmarks must be finite with shape ({len(indices)}, 3), got {points.shape}")
    right = points[(indices >= 36) & (indices < 42)]
    left = points[(indices >= 42) & (indices < 48)]
    if not len(right) or not len(left) or np.linalg.norm(left.mean(axis=0) - right.mean(axis=0)) < 1e-6:
        raise LandmarkFitError("the eye landmarks are missing or coincide; cannot find the head frame")
    template = schematic_ibug68_3d_mm()[indices]
    rotation = geometry.similarity_align(points, template, allow_scale=True).rotation
    origin = 0.5 * (left.mean(axis=0) + right.mean(axis=0))
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = -rotation @ origin
    return matrix


def registered_head_frame(vertices: ArrayLike, base_name: str) -> NDArray[np.float64]:
    """(4, 4) head frame of a registered face (n, 3) of base `base_name` (ibug68 or facereg48)."""
    base = str(base_name).removeprefix("base_")
    if base not in _BASE_IBUG:
        raise FaceRegError(f"no head frame for base model {base_name!r} (only ibug68 and facereg48 "
                           "start with their landmarks); use --frame scan")
    indices = np.asarray(_BASE_IBUG[base])
    return head_frame(np.asarray(vertices, dtype=np.float64)[:len(indices)], indices)


def registered_base_name(mesh_path: str | os.PathLike) -> str | None:
    """Base model of a registered OBJ: from its ``STEM.reg.npz`` sidecar, else from ``topology.npz``
    in its folder or the folder above (a registered dataset); None when neither is there."""
    path = Path(mesh_path)
    candidates = [path.with_name(path.stem + ".reg.npz"), path.parent / "topology.npz",
                  path.parent.parent / "topology.npz"]
    for candidate in candidates:
        if not candidate.is_file():
            continue
        try:
            with np.load(candidate, allow_pickle=False) as data:
                if "base_name" in data.files:
                    return str(data["base_name"])
        except (OSError, ValueError):
            continue
    return None


def in_frame(glb_arguments: dict, matrix: ArrayLike | None) -> dict:
    """``write_glb`` keyword arguments moved rigidly by `matrix` (4, 4): the vertices as points, the
    morph displacements by its rotation. None keeps them as they are."""
    if matrix is None:
        return glb_arguments
    matrix = np.asarray(matrix, dtype=np.float64)
    rotation = matrix[:3, :3]
    moved = dict(glb_arguments)
    moved["vertices"] = geometry.transform_points(np.asarray(glb_arguments["vertices"], dtype=np.float64), matrix)
    if glb_arguments.get("morph_targets"):
        moved["morph_targets"] = {name: np.asarray(d, dtype=np.float64) @ rotation.T
                                  for name, d in glb_arguments["morph_targets"].items()}
    return moved


def check_frame(frame: str) -> str:
    """`frame` if it is one of :data:`FRAMES`, else the CLI's one-line error."""
    if frame not in FRAMES:
        raise FaceRegError(f"unknown --frame {frame!r}; use head (y up, looking +z, origin between the "
                           "eyes) or scan (the scan's own frame)")
    return frame


def glb_in_head_frame(glb_arguments: dict, frame: str, base_name: str | None, *, what=None, mouth: bool = True,
                      note: Callable[[str], None] | None = None) -> dict:
    """``write_glb`` arguments of a registered face moved into the head frame (`frame` 'head') from
    its landmarks (its first base vertices); unchanged for 'scan', and, with a `note`, for a face
    whose landmarks are unknown (`base_name` None: no sidecar or topology, or a base that does not
    start with them). With `mouth`, the face gets its mouth bag first (:mod:`facereg.export.interior`).

    Parameters
    ----------
    glb_arguments : dict
        ``write_glb`` keyword arguments (vertices (n, 3) mm, morph targets (n, 3) mm, ...).
    frame : {'head', 'scan'}
    base_name : str or None
        Base model of the registered face (ibug68, facereg48).
    what : object, optional
        Names the face in the note when `base_name` is None.
    note : callable(str), optional
        Told, in one line, why the scan's frame was kept.
    """
    from facereg.export.interior import with_interior

    if mouth:
        glb_arguments = with_interior(glb_arguments, base_name)
    if frame == "scan":
        return glb_arguments
    try:
        if base_name is None:
            raise FaceRegError(f"{what}: no .reg.npz sidecar or topology.npz beside it")
        matrix = registered_head_frame(glb_arguments["vertices"], base_name)
    except FaceRegError as exc:
        if note is not None:
            note(f"note: kept the scan's frame ({str(exc).split(';')[0]}); the head frame needs a registered face")
        return glb_arguments
    return in_frame(glb_arguments, matrix)
