"""A model scan's unseen half filled in by its mirror image (bilateral symmetry of the face).

A model scanned from one side (a profile-ish scan: camera 45-70 deg to one side) has no surface
under the landmarks of its far side: the landmark file still gives them (off the surface), and
the matcher then carries them by the deformation field alone, which has no model surface there to
fit onto the input with. When the input shows that side (pose difference 70-180 deg) they land
10-20 mm off. :func:`complete_by_symmetry` adds to the model the mirror image, across the face's
symmetry plane (fitted to the left/right landmark pairs), of the triangles whose mirror falls
where the model has no surface; the far-side landmarks are then on (mirrored) surface and are
matched like the others.

Measured (widened synthetic database, bench/landmarks_wide_analysis.py): see
:mod:`facereg.landmarks.match` ("Unseen model landmarks").
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.mesh import FaceMesh

#: iBUG-68 left/right partners (index -> mirror index; the midline maps to itself).
_IBUG_PAIRS = ([(i, 16 - i) for i in range(8)] + [(17 + i, 26 - i) for i in range(5)]
               + [(31, 35), (32, 34), (36, 45), (37, 44), (38, 43), (39, 42), (40, 47), (41, 46),
                  (48, 54), (49, 53), (50, 52), (55, 59), (56, 58), (60, 64), (61, 63), (65, 67)])
_GAP_MM = 3.0          # a mirrored triangle is added where the model's nearest vertex is farther than this
_FILL_MM = 15.0       # ... and within this of a landmark it fills
_OFF_SURFACE_MM = 2.0  # as facereg.landmarks.match._ON_SURFACE_MM


def mirror_partners(names) -> NDArray[np.int64] | None:
    """(k,) index of each landmark's left/right partner (itself on the midline), or None when the
    names are not the iBUG-68 scheme's."""
    from facereg.schemes import IBUG68_NAMES

    if tuple(names) != tuple(IBUG68_NAMES):
        return None
    partner = np.arange(68)
    for a, b in _IBUG_PAIRS:
        partner[a], partner[b] = b, a
    return partner


def symmetry_plane(positions: ArrayLike, partner: NDArray) -> tuple[NDArray, NDArray]:
    """Unit normal (3,) and a point (3,) of the plane best mirroring `positions` (k, 3) onto
    their partners: normal along the mean partner-to-partner direction, through the mean of the
    pairs' midpoints and the midline points."""
    positions = np.asarray(positions, dtype=np.float64)
    index = np.arange(len(partner))
    left = index < partner
    chords = positions[left] - positions[partner[left]]
    normal = chords.sum(axis=0)
    normal /= max(float(np.linalg.norm(normal)), 1e-12)
    centre = np.vstack([0.5 * (positions[left] + positions[partner[left]]), positions[partner == index]]).mean(axis=0)
    return normal, centre


def complete_by_symmetry(model_mesh: FaceMesh, names, positions: ArrayLike) -> FaceMesh:
    """`model_mesh` with its mirror image added where it has no surface, when some landmark is
    off its surface (> 2 mm) and that landmark's partner is on it; else `model_mesh` itself.

    The added triangles are the model's, reflected across :func:`symmetry_plane` of the model's
    landmarks `positions` (k, 3) mm, winding reversed, sharing the model's UVs and texture (or
    carrying its vertex colours), kept where the reflected triangle is within 15 mm of a landmark
    it fills (one off the surface whose partner is on it) and its centre more than 3 mm from
    every vertex of the model's triangles. The model's own vertices and faces come first,
    unchanged.
    """
    from facereg.landmarks.memo import points_key

    partner = mirror_partners(names)
    if partner is None:
        return model_mesh
    positions = np.asarray(positions, dtype=np.float64)
    # Kept on the model object (as its cached properties are), so that the completed mesh's own
    # caches (trees, crops, samples) serve every run with this model, as the model's would.
    key = points_key(positions)
    kept = model_mesh.__dict__.get("_symmetric_completion")
    if kept is not None and kept[0] == key:
        return model_mesh if kept[1] is None else kept[1]
    from facereg.landmarks.memo import derived_model

    # a model from the model cache: the completion (and what is computed on it) is kept on disk too
    completed = derived_model(model_mesh, f"sym-{key}", lambda: _complete(model_mesh, partner, positions))
    model_mesh.__dict__["_symmetric_completion"] = (key, None if completed is model_mesh else completed)
    return completed


def _complete(model_mesh: FaceMesh, partner: NDArray, positions: NDArray) -> FaceMesh:
    off = model_mesh.closest_points(positions).distance_mm > _OFF_SURFACE_MM
    fillable = off & ~off[partner] & (partner != np.arange(len(partner)))
    if not fillable.any():
        return model_mesh
    from scipy.spatial import cKDTree

    normal, centre = symmetry_plane(positions, partner)
    vertices = model_mesh.vertices
    mirrored = vertices - 2.0 * ((vertices - centre) @ normal)[:, None] * normal
    # only around the landmarks it fills (not where both partners are unseen: under the chin)
    fill_tree = cKDTree(positions[fillable])
    near = np.isfinite(fill_tree.query(mirrored, distance_upper_bound=_FILL_MM)[0])
    region = np.flatnonzero(near[model_mesh.faces].all(axis=1))
    # the model's surface there: the vertices of its triangles (not vertices no triangle uses)
    on_surface = np.zeros(model_mesh.vertex_count, dtype=bool)
    on_surface[model_mesh.faces.ravel()] = True
    around = on_surface & np.isfinite(fill_tree.query(vertices, distance_upper_bound=_FILL_MM + _GAP_MM)[0])
    surface = cKDTree(vertices[around]) if around.any() else None
    centres = mirrored[model_mesh.faces[region]].mean(axis=1)
    gap = (np.full(len(region), np.inf) if surface is None
           else surface.query(centres, distance_upper_bound=_GAP_MM)[0])
    chosen = region[~np.isfinite(gap)]
    added = model_mesh.faces[chosen][:, ::-1]
    if len(added) == 0:
        return model_mesh
    used = np.zeros(model_mesh.vertex_count, dtype=bool)
    used[added.ravel()] = True
    used = np.flatnonzero(used)
    remap = np.full(model_mesh.vertex_count, -1, dtype=np.int64)
    remap[used] = model_mesh.vertex_count + np.arange(len(used))
    face_uv = None
    if model_mesh.face_uv is not None:
        face_uv = np.vstack([model_mesh.face_uv, model_mesh.face_uv[chosen][:, ::-1]])
    colors = None
    if model_mesh.vertex_colors is not None:
        colors = np.vstack([model_mesh.vertex_colors, model_mesh.vertex_colors[used]])
    return FaceMesh(vertices=np.vstack([vertices, mirrored[used]]), faces=np.vstack([model_mesh.faces, remap[added]]),
                    uv=model_mesh.uv, face_uv=face_uv, texture=model_mesh.texture, vertex_colors=colors,
                    colors_are_false=model_mesh.colors_are_false, source_unit=model_mesh.source_unit,
                    name=model_mesh.name)
