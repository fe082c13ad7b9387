"""Expression transfer between registered faces (paper section IV, figure 8).

A source person's displacement matrices ``M^k = V_k - V_0`` (expressions aligned to their neutral)
are applied to another person's registered neutral W_0, which shares the topology. Three methods:

``plain``
    ``W_k = W_0 + R M^k``: the displacements rotated into the target's frame, R being the rotation
    of the similarity (Umeyama) taking the source neutral onto the target neutral on the stable
    region. This is the paper's method plus the frame change.
``scaled``
    ``W_k = W_0 + s R M^k`` with ``s`` the ratio of the target's to the source's RMS radius of the
    stable region about its (weighted) centroid: a small face gets smaller motions.
``deformation``
    Deformation transfer (Sumner & Popovic 2004, "Deformation transfer for triangle meshes"): the
    per-triangle deformation gradients ``S_j = V~_j V_j^-1`` of source neutral -> expression (each
    triangle's frame being its two edges and its normal scaled by ``1/sqrt(|n|)``) are rotated into
    the target's frame (``R S_j R^T``) and the target vertices (plus one free fourth vertex per
    triangle) solved in least squares, ``min sum_j area_j |T_j(x) - S_j|_F^2``, with one sparse
    factorisation for all expressions and coordinates. The shared topology makes triangle j the
    same on both faces. The translation null space (one per connected component) is removed by
    pinning one vertex, then the solution is shifted so that its mean displacement on the stable
    region equals the scaled transfer's.

Outputs are in the target neutral's frame. By default the transferred displacement field is then
smoothed over the target neutral, crease-aware (:mod:`facereg.animation.smoothing`): the source's
registration noise and the deformation solve's zig-zag at thin triangles (a sawtooth upper lip)
would otherwise ride on the target face; ``smooth=False`` turns it off.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray

from facereg._validate import as_faces, as_points
from facereg.animation.interpolate import MorphAnimation, default_sequence, sequence_weights
from facereg.animation.person import (NEUTRAL, PersonMotion, check_same_topology, dataset_status,
                                      load_registered_mesh, person_from_dataset, person_from_files,
                                      person_motion, read_status)
from facereg.animation.reliability import vertex_weights
from facereg.animation.smoothing import smooth_displacements
from facereg.errors import DatasetError, InputFileError
from facereg.geometry import SimilarityFit, connected_component_labels, similarity_align
from facereg.io import save_mesh
from facereg.mesh import FaceMesh

METHODS = ("plain", "scaled", "deformation")


def _weights(mask: ArrayLike | None, n: int) -> NDArray[np.float64]:
    if mask is None:
        return np.ones(n)
    weights = np.asarray(mask, dtype=np.float64).ravel()
    if weights.shape != (n,) or (weights < 0).any() or weights.sum() <= 0:
        raise ValueError(f"mask must be (n,) = ({n},) non-negative with a positive sum")
    return weights

def anchor_components(displacement: NDArray, anchor: NDArray, labels: NDArray, used: NDArray,
                      weights: NDArray) -> NDArray[np.float64]:
    """Fix the free translation of each connected component of a gradient-domain solve.

    Each component (``labels`` (n,)) of every displacement field (k, n, 3) is shifted so that its
    `weights`-weighted mean equals that of `anchor` (k, n, 3); components the weights miss are anchored
    by all their vertices, and vertices no triangle uses (``used`` (n,) False) take `anchor`.
    `displacement` is modified in place and returned.
    """
    used_weight = used.astype(np.float64)
    count = int(labels.max()) + 1
    weights = weights * used_weight
    weights = np.where(np.bincount(labels, weights=weights, minlength=count)[labels] > 0, weights, used_weight)
    norm = np.maximum(np.bincount(labels, weights=weights, minlength=count), 1e-300)
    for e in range(len(displacement)):
        difference = anchor[e] - displacement[e]
        shift = np.stack([np.bincount(labels, weights=weights * difference[:, c], minlength=count)
                          for c in range(3)], axis=1) / norm[:, None]
        displacement[e] += shift[labels]
        displacement[e, ~used] = anchor[e, ~used]
    return displacement


def neutral_similarity(source_neutral: ArrayLike, target_neutral: ArrayLike, *,
                       mask: ArrayLike | None = None) -> SimilarityFit:
    """Similarity taking the source neutral onto the target neutral on the stable region (Umeyama)."""
    source = as_points(source_neutral, name="source_neutral")
    target = as_points(target_neutral, name="target_neutral", count=len(source))
    return similarity_align(source, target, weights=_weights(mask, len(source)), allow_scale=True)


def rms_radius(vertices: ArrayLike, *, mask: ArrayLike | None = None) -> float:
    """Weighted RMS distance (mm) of the vertices from their weighted centroid."""
    vertices = as_points(vertices, name="vertices")
    w = _weights(mask, len(vertices))
    w = w / w.sum()
    centred = vertices - w @ vertices
    return float(np.sqrt(w @ (centred ** 2).sum(axis=1)))


def face_size_ratio(source_neutral: ArrayLike, target_neutral: ArrayLike, *,
                    mask: ArrayLike | None = None) -> float:
    """Target size over source size: ratio of the stable region's RMS radii (see :func:`rms_radius`)."""
    return rms_radius(target_neutral, mask=mask) / rms_radius(source_neutral, mask=mask)


# ----- deformation transfer --------------------------------------------------------------------------
def triangle_frames(vertices: NDArray, faces: NDArray) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Sumner-Popovic frames (m, 3, 3): columns e1 = v1 - v0, e2 = v2 - v0, n / sqrt(|n|).

    Returns the frames and a (m,) mask of the non-degenerate ones (area above 1e-12 of the median).
    """
    corners = vertices[faces]
    e1 = corners[:, 1] - corners[:, 0]
    e2 = corners[:, 2] - corners[:, 0]
    normal = np.cross(e1, e2)
    length = np.linalg.norm(normal, axis=1)
    median = float(np.median(length)) if len(length) else 0.0
    valid = length > max(median, 1e-300) * 1e-12
    scaled = normal / np.sqrt(np.where(valid, length, 1.0))[:, None]
    return np.stack([e1, e2, scaled], axis=2), valid


def deformation_gradients(rest: ArrayLike, deformed: ArrayLike, faces: ArrayLike) -> NDArray[np.float64]:
    """(k, m, 3, 3) per-triangle deformation gradients ``S_j = V~_j V_j^-1`` (Sumner & Popovic 2004).

    Parameters
    ----------
    rest : (n, 3) float
    deformed : (k, n, 3) or (n, 3) float
    faces : (m, 3) int

    Degenerate rest or deformed triangles get the identity.
    """
    rest = as_points(rest, name="rest")
    faces = as_faces(faces, vertex_count=len(rest))
    deformed = np.asarray(deformed, dtype=np.float64).reshape(-1, len(rest), 3)
    rest_frames, rest_valid = triangle_frames(rest, faces)
    # S V = V~  <=>  V^T S^T = V~^T, solved per triangle.
    safe_rest = np.where(rest_valid[:, None, None], rest_frames, np.eye(3))
    gradients = np.empty((len(deformed), len(faces), 3, 3))
    for k, vertices in enumerate(deformed):
        frames, valid = triangle_frames(vertices, faces)
        ok = rest_valid & valid
        frames = np.where(ok[:, None, None], frames, safe_rest)
        gradients[k] = np.swapaxes(np.linalg.solve(np.swapaxes(safe_rest, 1, 2), np.swapaxes(frames, 1, 2)), 1, 2)
    return gradients


class DeformationTransfer:
    """Least-squares solve of target vertices from deformation gradients; factorised once per target.

    Parameters
    ----------
    target_neutral : (n, 3) float
        The target's rest shape, mm.
    faces : (m, 3) int
        The shared topology.
    """

    def __init__(self, target_neutral: ArrayLike, faces: ArrayLike):
        self.neutral = as_points(target_neutral, name="target_neutral")
        n = len(self.neutral)
        self.faces = as_faces(faces, vertex_count=n)
        frames, valid = triangle_frames(self.neutral, self.faces)
        self.valid_faces = np.flatnonzero(valid)
        faces_v = self.faces[valid]
        m = len(faces_v)
        inverse = np.linalg.inv(frames[valid])                     # (m, 3, 3) W_j^-1
        area = 0.5 * np.linalg.norm(np.cross(frames[valid, :, 0], frames[valid, :, 1]), axis=1)
        root_area = np.sqrt(area)
        # Row (j, l) of T_j = X_j W_j^-1, X_j = [x1 - x0, x2 - x0, x3 - x0], x3 the free 4th vertex.
        data = np.empty((m, 3, 4))
        data[:, :, 1:] = np.swapaxes(inverse, 1, 2)                 # [j, l, c] = W^-1[j, c, l]
        data[:, :, 0] = -data[:, :, 1:].sum(axis=2)
        data *= root_area[:, None, None]
        columns = np.concatenate([faces_v, (n + np.arange(m))[:, None]], axis=1)   # (m, 4)
        columns = np.broadcast_to(columns[:, None, :], (m, 3, 4))
        rows = np.broadcast_to(np.arange(3 * m).reshape(m, 3, 1), (m, 3, 4))
        matrix = scipy.sparse.csr_matrix((data.ravel(), (rows.ravel(), columns.ravel())), shape=(3 * m, n + m))
        self._root_area = root_area
        # Unknowns: vertices some valid triangle uses, and the 4th vertices; one pinned per component.
        used = np.zeros(n, dtype=bool)
        used[faces_v] = True
        labels = connected_component_labels(faces_v, n)
        _, first = np.unique(np.where(used, labels, -1), return_index=True)
        pinned = first[used[first]]
        free = np.concatenate([np.flatnonzero(used & ~np.isin(np.arange(n), pinned)), n + np.arange(m)])
        self._labels, self._used, self._free = labels, used, free
        self._matrix_free = matrix[:, free].tocsc()
        normal = (self._matrix_free.T @ self._matrix_free).tocsc()
        self._solver = scipy.sparse.linalg.splu(normal, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                                options=dict(SymmetricMode=True))

    def solve(self, gradients: ArrayLike, anchor_displacements: ArrayLike, *,
              mask: ArrayLike | None = None) -> NDArray[np.float64]:
        """(k, n, 3) target displacements (mm) whose triangles follow the gradients (k, m, 3, 3).

        Parameters
        ----------
        gradients : (k, m, 3, 3) float
            Deformation gradients in the target's frame, one set per expression.
        anchor_displacements : (k, n, 3) float
            Displacements fixing the free translation (the plain transfer): the solution is shifted
            so that its `mask`-weighted mean displacement per connected component equals theirs.
            Vertices no valid triangle uses take them unchanged.
        mask : (n,) bool or float, optional
            Weights of that mean (the stable region); uniform if None or zero on a component.
        """
        n = len(self.neutral)
        gradients = np.asarray(gradients, dtype=np.float64).reshape(-1, len(self.faces), 3, 3)
        anchor = np.asarray(anchor_displacements, dtype=np.float64).reshape(-1, n, 3)
        k = len(gradients)
        # Right-hand sides: b[(j, l), (e, r)] = sqrt(area_j) S_e[j, r, l].
        s = gradients[:, self.valid_faces]                                     # (k, m, 3, 3)
        rhs = np.transpose(s, (1, 3, 0, 2)) * self._root_area[:, None, None, None]   # (m, l, k, r)
        rhs = rhs.reshape(-1, 3 * k)
        solution = self._solver.solve(np.asarray(self._matrix_free.T @ rhs))   # pinned vertices at 0
        positions = np.zeros((n + len(self.valid_faces), 3 * k))
        positions[self._free] = solution
        positions = positions[:n].reshape(n, k, 3).transpose(1, 0, 2)          # (k, n, 3)
        displacement = positions - self.neutral[None]
        return anchor_components(displacement, anchor, self._labels, self._used, _weights(mask, n))


def transfer_displacements(source_neutral: ArrayLike, source_displacements: ArrayLike, target_neutral: ArrayLike,
                           *, method: str = "plain", faces: ArrayLike | None = None,
                           mask: ArrayLike | None = None, frame: str = "similarity",
                           solver: DeformationTransfer | None = None, smooth: bool = True) -> NDArray[np.float64]:
    """Displacements (k, n, 3) mm for the target neutral reproducing the source's expressions.

    Parameters
    ----------
    source_neutral : (n, 3) float
        The source person's registered neutral, mm.
    source_displacements : (k, n, 3) float
        ``M^k = V_k - V_0`` with each V_k aligned to the source neutral (:func:`align_expressions`).
    target_neutral : (n, 3) float
        The target's registered neutral (same topology), in its own frame.
    method : {"plain", "scaled", "deformation"}
        See the module docstring.
    faces : (m, 3) int
        The shared triangles; needed by "deformation" and by the smoothing.
    mask : (n,) bool or float, optional
        Stable region for the neutral-to-neutral similarity, the size ratio and the translation of
        deformation transfer; all vertices if None.
    frame : {"similarity", "shared"}
        "similarity": rotate the displacements by the rotation of the source-to-target neutral
        similarity (scans in arbitrary frames). "shared": the neutrals are already in one frame
        (e.g. both built in the ICT model frame); no rotation.
    solver : DeformationTransfer, optional
        A factorisation of this target made before (reused across sources); built if None.
    smooth : bool
        Smooth the result over the target neutral (crease-aware,
        :func:`~facereg.animation.smoothing.smooth_displacements`); needs `faces` (without them
        nothing is smoothed).

    Returns
    -------
    (k, n, 3) float
        Target displacements in the target's frame; ``target_neutral + result[k]`` is expression k.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    source = as_points(source_neutral, name="source_neutral")
    target = as_points(target_neutral, name="target_neutral", count=len(source))
    displacements = np.asarray(source_displacements, dtype=np.float64).reshape(-1, len(source), 3)
    if frame not in ("similarity", "shared"):
        raise ValueError(f"frame must be 'similarity' or 'shared', got {frame!r}")
    rotation = neutral_similarity(source, target, mask=mask).rotation if frame == "similarity" else np.eye(3)
    rotated = displacements @ rotation.T
    if method != "deformation":
        moved = rotated * face_size_ratio(source, target, mask=mask) if method == "scaled" else rotated
        return smooth_displacements(moved, target, faces) if smooth and faces is not None else moved
    if faces is None:
        raise ValueError("deformation transfer needs faces")
    faces = as_faces(faces, vertex_count=len(source))
    gradients = deformation_gradients(source, source[None] + displacements, faces)
    gradients = rotation @ gradients @ rotation.T          # into the target's frame: R S R^T
    # Deformation transfer adapts the motion to the target's size, so its translation is anchored
    # on the size-scaled plain transfer.
    anchor = rotated * face_size_ratio(source, target, mask=mask)
    if solver is None:
        solver = DeformationTransfer(target, faces)
    elif len(solver.neutral) != len(target) or not np.array_equal(solver.faces, faces):
        raise ValueError("solver was built for another target or topology")
    moved = solver.solve(gradients, anchor, mask=mask)
    return smooth_displacements(moved, target, faces) if smooth else moved


# ----- high-level: files in, MorphAnimation out ------------------------------------------------------
def frame_mask(motion: PersonMotion, target_status: ArrayLike | None = None) -> NDArray[np.float64]:
    """(n,) weights of the neutral-to-neutral fit: the source's stable region x both neutrals' reliability."""
    mask = np.asarray(motion.mask, dtype=np.float64)
    for weights in (motion.weights, vertex_weights(target_status)):
        if weights is not None and (mask * weights).sum() > 0:
            mask = mask * weights
    return mask


def transfer_motion(motion: PersonMotion, target: FaceMesh, *, method: str = "plain",
                    target_status: ArrayLike | None = None, solver: DeformationTransfer | None = None,
                    fps: float = 30.0, hold_s: float = 0.5, transition_s: float = 0.5,
                    ease: str = "linear", smooth: bool = True) -> MorphAnimation:
    """A source person's motion (:func:`~facereg.animation.person.person_motion`) on a target neutral.

    The neutral-to-neutral similarity (frame and size) is fitted on the source's stable region,
    weighted by the reliability of both neutrals' vertices (`target_status`: the target's
    registration flags, if known). The animation visits the expressions in turn from and back
    to neutral; the target keeps its UVs and texture. `smooth` as in :func:`transfer_displacements`.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    mask = frame_mask(motion, target_status)
    target_displacements = transfer_displacements(motion.neutral, motion.displacements, target.vertices,
                                                  method=method, faces=target.faces, mask=mask, solver=solver,
                                                  smooth=smooth)
    names = list(motion.names)
    keyframes = sequence_weights(default_sequence(names), fps=fps, hold_s=hold_s, transition_s=transition_s,
                                 ease=ease, targets=names)
    return MorphAnimation(np.array(target.vertices), np.array(target.faces), names, target_displacements,
                          keyframes.times_s, keyframes.weights, target.uv, target.face_uv, target.texture,
                          name="transfer")


def transfer_expressions(source_neutral: str | os.PathLike, sources: Sequence[str | os.PathLike],
                         target: str | os.PathLike, *, method: str = "plain", unit: str | None = None,
                         mask: ArrayLike | None = None, fill: bool = True, fps: float = 30.0, hold_s: float = 0.5,
                         transition_s: float = 0.5, ease: str = "linear", smooth: bool = True) -> MorphAnimation:
    """Transfer expressions given as registered OBJ files onto a registered target neutral (OBJ).

    Each source expression is aligned rigidly to the source neutral on the stable region, its
    displacements are transferred (`method`, see :func:`transfer_displacements`) and become one
    morph target named after the source file's stem; the animation visits them in turn from and
    back to neutral. The target keeps its UVs and texture.

    When a registration sidecar ``<stem>.reg.npz`` is beside a file (``facereg register`` and
    ``register-dataset`` write one), its status flags are used: vertices off the scan weigh 0 in
    the alignment and their displacements are filled from reliable neighbours (`fill`). The
    transferred displacements are smoothed crease-aware over the target unless ``smooth=False``.

    Write the result with ``write_glb(out.glb, **result.glb_arguments())`` or one OBJ per
    expression with :func:`write_expression_objs`.

    Raises
    ------
    InputFileError
        A file is missing or unreadable, or two sources have the same name.
    DatasetError
        The meshes are not in one registered topology.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if not sources:
        raise InputFileError("no source expressions given; pass at least one --source mesh")
    person = person_from_files(source_neutral, sources, unit=unit)
    target_mesh = load_registered_mesh(target, unit=unit)
    check_same_topology({str(source_neutral): person.neutral, str(target): target_mesh})
    motion = person_motion(person, mask=mask, fill=fill)
    return transfer_motion(motion, target_mesh, method=method,
                           target_status=read_status(target, target_mesh.vertex_count), fps=fps, hold_s=hold_s,
                           transition_s=transition_s, ease=ease, smooth=smooth)


def transfer_person(registered_dir, source: str, target: str, *,
                    expressions: Sequence[str] | None = None, method: str = "plain",
                    mask: ArrayLike | None = None, fill: bool = True, fps: float = 30.0, hold_s: float = 0.5,
                    transition_s: float = 0.5, ease: str = "linear", smooth: bool = True) -> MorphAnimation:
    """:func:`transfer_expressions` for two people of a registered-dataset folder.

    `expressions` defaults to every non-neutral expression the source has. The target is the
    target person's registered neutral with its baked texture; the sidecars' status flags are
    used as in :func:`transfer_expressions`.
    """
    from facereg.registration.dataset import RegisteredDataset, open_registered

    dataset = registered_dir if isinstance(registered_dir, RegisteredDataset) else open_registered(registered_dir)
    motion = person_motion(person_from_dataset(dataset, source, expressions=expressions), mask=mask, fill=fill)
    if NEUTRAL not in dataset.subject_expressions(target):
        raise DatasetError(f"{target} has no registered neutral", path=dataset.root / target)
    return transfer_motion(motion, dataset.mesh(target, NEUTRAL), method=method,
                           target_status=dataset_status(dataset, target, NEUTRAL), fps=fps, hold_s=hold_s,
                           transition_s=transition_s, ease=ease, smooth=smooth)


def write_expression_objs(folder: str | os.PathLike, animation: MorphAnimation, *,
                          texture_mesh: FaceMesh | None = None) -> list[Path]:
    """Write every morph target at weight 1 as ``folder/<target name>.obj`` (mm, target's texture)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    base = texture_mesh if texture_mesh is not None else FaceMesh(
        animation.vertices, animation.faces, uv=animation.uv, face_uv=animation.face_uv,
        texture=animation.texture)
    written = []
    for name in animation.target_names:
        written += save_mesh(folder / f"{name}.obj", base.with_vertices(animation.target(name)))
    return written
