"""Automatic caricatures: a person's difference from the mean face, exaggerated (paper figure 10).

The mean face of a set of registered neutrals is their vertex-wise average after a generalised
Procrustes alignment (rigid by default, similarity optional; Blanz & Vetter 1999 use the mean the
same way). A caricature is ``C = P + (f - 1)(P - mu) = mu + f (P - mu)`` with the mean mu aligned
onto the person P: factor 0 gives the mean, 1 the person, > 1 exaggerates. As an animation, the
mean is the base mesh and one morph target ``C - mu`` is animated from weight 0 to 1.

The difference ``d = P - mu`` holds both registrations' noise (a vertex a little off along the
surface on one face and not on the other), which a factor of 2 doubles into cracks and folds. By
default only its smooth part is exaggerated: with ``S d`` the crease-aware smoothing of the
difference over the person (:func:`~facereg.animation.smoothing.smooth_displacements`),
``C = mu + min(max(f, 0), 1) (d - S d) + f S d``. For 0 <= f <= 1 this is exactly
``mu + f d`` (0 the mean, 1 the person); for f > 1 it is ``P + (f - 1) S d``: the person with
their own fine detail, the noise never amplified beyond one time. ``smooth=False`` gives
``mu + f d``.

Exaggerating still turns some triangles over where the difference changes fast across the
surface (james x 2 against the template: 1069 fold-overs against the base triangles with the
smoothing alone, mostly on the forehead and the nose bridge). A factor above 1 is therefore
followed by a local untangle (:func:`facereg.registration.quality.untangle_free`): each vertex of a
triangle facing against the same triangle on the person moves into its fan's kernel, and what
is still folded opens as a membrane held by its neighbours; the mesh border stays. Measured on
james x 2 (bench/transfer.py): 1069 -> 321 fold-overs, 97.7 % of the exaggeration (``C - P``,
projected on the unrepaired one) kept, largest vertex move 12 mm.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg._validate import as_points
from facereg.animation.interpolate import MorphAnimation
from facereg.animation.person import NEUTRAL, dataset_status
from facereg.animation.reliability import fill_unreliable, reliable_vertices
from facereg.animation.smoothing import smooth_displacements
from facereg.errors import DatasetError
from facereg.geometry import similarity_align, transform_points


class MeanFace(NamedTuple):
    """Result of :func:`mean_face`."""

    mean: NDArray[np.float64]       # (n, 3) mm, in the frame of the first face
    aligned: NDArray[np.float64]    # (p, n, 3) every face aligned onto the mean
    matrices: NDArray[np.float64]   # (p, 4, 4) face i -> mean frame


def _faces_stack(faces: ArrayLike) -> NDArray[np.float64]:
    stack = np.ascontiguousarray(faces, dtype=np.float64)
    if stack.ndim != 3 or stack.shape[2] != 3 or len(stack) == 0:
        raise ValueError(f"neutrals must have shape (p, n, 3) with p >= 1, got {np.shape(faces)}")
    if not np.isfinite(stack).all():
        raise ValueError("neutrals contain NaN or infinite values")
    return stack


def mean_face(neutrals: ArrayLike, *, mask: ArrayLike | None = None, allow_scale: bool = False,
              iterations: int = 10, tolerance_mm: float = 1e-6) -> MeanFace:
    """Mean of registered neutrals after generalised Procrustes alignment.

    Every face is aligned onto the current mean (start: the first face), the mean is recomputed,
    and this repeats until it moves less than `tolerance_mm`. With `allow_scale`, the mean is
    rescaled after each round to the faces' average RMS radius, so it cannot shrink.

    Parameters
    ----------
    neutrals : (p, n, 3) float
        Registered neutral faces, mm, any head poses.
    mask : (n,) bool or float, optional
        Weights of the alignment (e.g. the stable region); all vertices if None.
    allow_scale : bool
        Similarity instead of rigid alignment (the mean of face *shapes* regardless of size).
    """
    stack = _faces_stack(neutrals)
    weights = None if mask is None else np.asarray(mask, dtype=np.float64)
    mean = stack[0].copy()
    matrices = np.tile(np.eye(4), (len(stack), 1, 1))
    aligned = stack.copy()
    size = np.mean([_rms(face) for face in stack]) if allow_scale else None
    for _ in range(max(1, iterations)):
        for i, face in enumerate(stack):
            fit = similarity_align(face, mean, weights=weights, allow_scale=allow_scale)
            matrices[i] = fit.matrix
            aligned[i] = transform_points(face, fit.matrix)
        new_mean = aligned.mean(axis=0)
        if allow_scale:
            centre = new_mean.mean(axis=0)
            new_mean = centre + (new_mean - centre) * (size / max(_rms(new_mean), 1e-300))
        change = float(np.abs(new_mean - mean).max())
        mean = new_mean
        if change < tolerance_mm:
            break
    return MeanFace(mean, aligned, matrices)


def _rms(vertices: NDArray) -> float:
    return float(np.sqrt(((vertices - vertices.mean(axis=0)) ** 2).sum(axis=1).mean()))


def mean_onto(person: ArrayLike, mean: ArrayLike, *, mask: ArrayLike | None = None,
              allow_scale: bool = False) -> NDArray[np.float64]:
    """(n, 3) the mean face moved rigidly (or by a similarity) onto the person's frame."""
    person = as_points(person, name="person")
    mean = as_points(mean, name="mean", count=len(person))
    fit = similarity_align(mean, person, weights=None if mask is None else np.asarray(mask, dtype=np.float64),
                           allow_scale=allow_scale)
    return transform_points(mean, fit.matrix)


def exaggerate(person: ArrayLike, mean: ArrayLike, factor: float, *, faces: ArrayLike | None = None,
               reliable: ArrayLike | None = None, smooth: bool = True,
               untangle: bool = True) -> NDArray[np.float64]:
    """``mean + factor (person - mean)``: 0 gives the mean, 1 the person (both in one frame, mm).

    With `faces` and `reliable` ((n,) bool: vertices on the scan in both faces, e.g.
    :func:`~facereg.animation.reliability.reliable_vertices` of their statuses), the difference at the
    other vertices is filled smoothly from reliable neighbours, so a border or hole of either face is
    not exaggerated into a spike.

    With `smooth` (default; needs `faces`), factors outside [0, 1] exaggerate only the crease-aware
    smoothed difference (module notes); factors in [0, 1] are unaffected. Without `faces` there is
    nothing to smooth over and the plain formula is used.

    With `untangle` (default; needs `faces`), a factor above 1 is followed by
    :func:`~facereg.registration.quality.untangle_free` against the person's own triangle normals
    (module notes): the triangles the exaggeration turned over are opened locally, the rest of the
    caricature is unchanged.
    """
    person = as_points(person, name="person")
    mean = as_points(mean, name="mean", count=len(person))
    difference = person - mean
    if reliable is not None:
        if faces is None:
            raise ValueError("reliable needs faces")
        difference = fill_unreliable(difference, faces, reliable)
    factor = float(factor)
    if smooth and faces is not None and not 0.0 <= factor <= 1.0:
        smooth_part = smooth_displacements(difference, person, faces)
        result = mean + min(max(factor, 0.0), 1.0) * (difference - smooth_part) + factor * smooth_part
    else:
        result = mean + factor * difference
    if untangle and faces is not None and factor > 1.0:
        from facereg.geometry import face_normals
        from facereg.registration.quality import untangle_free

        faces = np.asarray(faces, dtype=np.int64)
        result = untangle_free(result, faces, face_normals(person, faces))
    return result


def caricature_animation(person: ArrayLike, mean: ArrayLike, faces: ArrayLike, *, factor: float = 1.5,
                         duration_s: float = 2.0, uv: ArrayLike | None = None, face_uv: ArrayLike | None = None,
                         texture: ArrayLike | None = None, name: str = "caricature",
                         reliable: ArrayLike | None = None, smooth: bool = True) -> MorphAnimation:
    """Morph from the mean (weight 0) to the caricature of `factor` (weight 1) over `duration_s`.

    `mean` must already be in the person's frame (:func:`mean_onto`). The morph target
    ``"caricature"`` is the caricature minus the mean (:func:`exaggerate`). With ``smooth=False``
    it is ``factor (person - mean)``: weight w shows the caricature of factor ``w x factor`` and
    weight ``1 / factor`` is the person. With `smooth` (default) the unsmoothed remainder of the
    difference is in the target at unit amplitude, so weight w scales the noise by w <= 1 and
    weight ``1 / factor`` is the person up to ``(1 - 1 / factor)`` of that remainder.
    `reliable` as in :func:`exaggerate`.
    """
    person = as_points(person, name="person")
    mean = as_points(mean, name="mean", count=len(person))
    if duration_s <= 0:
        raise ValueError("duration_s must be > 0")
    displacement = (exaggerate(person, mean, factor, faces=faces, reliable=reliable, smooth=smooth) - mean)[None]
    times = np.array([0.0, float(duration_s)])
    weights = np.array([[0.0], [1.0]])
    return MorphAnimation(mean, np.asarray(faces, dtype=np.int64), ["caricature"], displacement, times, weights,
                          None if uv is None else np.asarray(uv), None if face_uv is None else np.asarray(face_uv),
                          None if texture is None else np.asarray(texture), name=name)


class Caricature(NamedTuple):
    """Result of :func:`caricature`."""

    vertices: NDArray[np.float64]     # (n, 3) the caricature, in the person's frame, mm
    mean: NDArray[np.float64]         # (n, 3) the dataset's mean aligned onto the person
    animation: MorphAnimation         # mean -> caricature morph, with the person's texture
    people: list[str]                 # whose neutrals made the mean


def caricature(registered_dir, person: str, *, factor: float = 1.5,
               expression: str = NEUTRAL, allow_scale: bool = False, duration_s: float = 2.0,
               smooth: bool = True) -> Caricature:
    """Caricature of one person of a registered dataset against the dataset's mean neutral.

    Parameters
    ----------
    registered_dir : path or RegisteredDataset
        Registered-dataset folder; every subject with a registered neutral joins the mean.
    person : str
        Subject to caricature.
    factor : float
        Exaggeration: 0 the mean, 1 the person, 1.5 half as different again.
    expression : str
        Which of the person's scans to exaggerate (default the neutral).
    allow_scale : bool
        Similarity alignment for the mean (remove face-size differences) instead of rigid.
    duration_s : float
        Length of the morph animation, s.
    smooth : bool
        Exaggerate only the crease-aware smoothed difference (module notes); False: the plain
        ``mean + factor (person - mean)``.

    Returns
    -------
    Caricature
        Write ``result.animation`` with ``write_glb(out, **result.animation.glb_arguments())``, or
        the static ``result.vertices`` with the person's mesh (``save_mesh``).
    """
    from facereg.registration.dataset import RegisteredDataset, open_registered

    dataset = registered_dir if isinstance(registered_dir, RegisteredDataset) else open_registered(registered_dir)
    people = [s for s in dataset.subjects if dataset.has(s, NEUTRAL)]
    if expression not in dataset.subject_expressions(person):   # DatasetError for an unknown person
        raise DatasetError(f"{person} has no registered {expression!r}", path=dataset.root / person)
    if len(people) < 2:
        raise DatasetError(f"a mean face needs at least 2 registered neutrals, found {len(people)}",
                           path=dataset.root)
    neutrals = np.stack([dataset.vertices(p, NEUTRAL) for p in people])
    mean = mean_face(neutrals, allow_scale=allow_scale).mean
    person_mesh = dataset.mesh(person, expression)
    mean_here = mean_onto(person_mesh.vertices, mean, allow_scale=allow_scale)
    # The mean is measured only where every face that made it is on its scan.
    reliable = reliable_vertices(*(dataset_status(dataset, p, NEUTRAL) for p in people),
                                 dataset_status(dataset, person, expression))
    animation = caricature_animation(person_mesh.vertices, mean_here, dataset.faces, factor=factor,
                                     duration_s=duration_s, uv=person_mesh.uv, face_uv=person_mesh.face_uv,
                                     texture=person_mesh.texture, name=f"{person}_caricature", reliable=reliable,
                                     smooth=smooth)
    vertices = animation.vertices + animation.displacements[0]   # the exaggerated face (weight 1)
    return Caricature(vertices, mean_here, animation, people)
