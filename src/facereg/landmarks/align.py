"""Similarity pre-alignment of a landmarked model face onto an input scan.

Scans arrive in any pose and position (the unit is already mm: :func:`facereg.io.load_mesh`
converted it). Before the structural matcher compares edge vectors, the model's face and
landmarks are moved into the input's frame by a similarity transform (rotation, translation and a
uniform scale for the size difference between people):

1. **Face region of the model**: model vertices within `margin_mm` of a landmark (the face the
   landmarks span, not the model's ears, neck or forehead), thinned to one point per cell of
   `spacing_mm`.
2. **Coarse hypotheses**: each face's *facing direction* is its area-weighted mean normal (a scan
   is seen from its camera side, so normals average to "forward"; it follows yaw and pitch). The
   rotation takes the model's facing direction and *up* (chin -> brows, from the landmark names)
   to the input's facing direction and the model's up projected on the input's image plane, then
   rolls about the facing axis by `rolls_deg` (0, 45, ..., 315: an input in another axis
   convention, e.g. y down, still aligns). Translations put the model's nose tip on the input's
   most forward point, or the face centroid on the centroid of the input's forward-facing half.
3. **Trimmed point-to-plane similarity ICP** (Chetverikov et al. 2002; Chen & Medioni 1992): each iteration pairs model
   samples with their closest input surface points, drops pairs whose normals disagree and the
   worst ``1 - trim`` fraction (expressions move the mouth and jaw; scans have extra neck,
   hair or missing parts), and solves the linearised similarity update, with the scale clamped to
   ``[1 / (1 + max_scale_change), 1 + max_scale_change]`` (both faces are mm: only the size of
   the person differs). All starts run 8 rigid iterations on a coarse sample against the nearest
   input vertices (kd-tree, ~20x cheaper than exact closest points); the best (truncated mean
   distance, 10 mm cap; the runner-up too when within 15 %) is refined on the full sample
   against exact closest surface points.

With three or more pinned landmarks the similarity between the model's and the pinned positions
is the only start. Measured on the menpo3d pair (template -> james, 6.8 % size difference) and
on synthetic scans (yaw +-20 deg, pitch +-10 deg, roll +-6 deg, any translation), see
bench/landmarks.py.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from facereg import geometry
from facereg.errors import LandmarkFitError
from facereg.mesh import FaceMesh

_UPPER_GROUPS = ("eye_", "brow_", "nose_bridge_0")
_LOWER_GROUPS = ("lip_", "jaw_07", "jaw_08", "jaw_09")
_NOSE_TIP = "nose_bridge_3"   # iBUG 30
_CENTRAL_RADIUS_MM = 60.0
# (pitch, yaw) offsets tried about each roll: the facing directions of two faces differ by a few
# degrees (chin, nose and brow shapes differ), and a start within ~10 deg converges.
_TILTS_DEG = ((0.0, 0.0), (12.0, 0.0), (-12.0, 0.0), (0.0, 12.0), (0.0, -12.0))


class Alignment(NamedTuple):
    matrix: NDArray[np.float64]   # (4, 4) similarity taking model coordinates to the input frame
    scale: float                  # its uniform scale (input size / model size)
    rms_mm: float                 # RMS distance of the kept (trimmed) face samples after the fit
    inlier_fraction: float        # share of face samples within 3 mm of the input surface
    hypothesis: int               # index of the coarse start that won (-1: pinned start)


def face_region_mask(mesh: FaceMesh, landmark_positions: ArrayLike, *, margin_mm: float = 15.0
                     ) -> NDArray[np.bool_]:
    """(n,) True for vertices within `margin_mm` of some landmark (k, 3) mm."""
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(np.asarray(landmark_positions, dtype=np.float64)).query(mesh.vertices)
    return distance <= margin_mm


def _thin(points: NDArray, spacing: float) -> NDArray[np.int64]:
    """One index per cubic cell of side `spacing` (the cell's point closest to its centre)."""
    origin = points.min(axis=0)
    cells = np.floor((points - origin) / spacing).astype(np.int64)
    offset = np.linalg.norm(points - (origin + (cells + 0.5) * spacing), axis=1)
    order = np.lexsort((offset, cells[:, 2], cells[:, 1], cells[:, 0]))
    sorted_cells = cells[order]
    first = np.ones(len(order), dtype=bool)
    first[1:] = np.any(sorted_cells[1:] != sorted_cells[:-1], axis=1)
    return np.sort(order[first])


def _mean_normal(mesh: FaceMesh, face_mask: NDArray | None = None) -> NDArray[np.float64]:
    weighted = mesh.face_normals * mesh.face_areas[:, None]
    if face_mask is not None:
        weighted = weighted[face_mask]
    total = weighted.sum(axis=0)
    norm = np.linalg.norm(total)
    if norm < 1e-12:
        raise LandmarkFitError("cannot tell which way the face looks (normals cancel out): "
                               "is this a closed head? crop it to the face", path=mesh.name or None)
    return total / norm


def _frame(forward: NDArray, up: NDArray) -> NDArray[np.float64]:
    """Rotation matrix with columns (right, up, forward), up made orthogonal to forward."""
    up = up - forward * (up @ forward)
    norm = np.linalg.norm(up)
    if norm < 1e-9:   # up parallel to forward: any perpendicular
        up = np.cross(forward, [1.0, 0.0, 0.0] if abs(forward[0]) < 0.9 else [0.0, 1.0, 0.0])
        norm = np.linalg.norm(up)
    up = up / norm
    return np.stack([np.cross(up, forward), up, forward], axis=1)


def _model_up(names, positions: NDArray) -> NDArray[np.float64] | None:
    upper = [i for i, n in enumerate(names) if n.startswith(_UPPER_GROUPS)]
    lower = [i for i, n in enumerate(names) if n.startswith(_LOWER_GROUPS)]
    if not upper or not lower:
        return None
    return positions[upper].mean(axis=0) - positions[lower].mean(axis=0)


def _matrix(rotation: NDArray, scale: float, translation: NDArray) -> NDArray[np.float64]:
    matrix = np.eye(4)
    matrix[:3, :3] = scale * rotation
    matrix[:3, 3] = translation
    return matrix


def _pairs(target: FaceMesh, points: NDArray, exact: bool) -> tuple[NDArray, NDArray, NDArray]:
    """Closest target points, distances and target normals for `points` (k, 3)."""
    if exact:
        closest = target.closest_points(points)
        return closest.points, closest.distance_mm, target.face_normals[closest.face_index]
    distance, index = target.kdtree.query(points)
    return target.vertices[index], distance, target.vertex_normals[index]


def _point_to_plane_step(moved: NDArray, closest: NDArray, normals: NDArray, allow_scale: bool
                         ) -> NDArray[np.float64]:
    """(4, 4) small similarity update minimising sum(((x' - q) . n)^2), linearised about `moved`.

    x' = c + (1 + ds) R(w) (x - c) + t with c the centroid (well conditioned far from the origin).
    """
    centre = moved.mean(axis=0)
    local = moved - centre
    columns = [np.cross(local, normals), normals]
    if allow_scale:
        columns.append(np.einsum("ij,ij->i", local, normals)[:, None])
    design = np.concatenate(columns, axis=1)
    rhs = -np.einsum("ij,ij->i", moved - closest, normals)
    solution = np.linalg.lstsq(design, rhs, rcond=None)[0]
    rotation = Rotation.from_rotvec(solution[:3]).as_matrix()
    scale = 1.0 + (solution[6] if allow_scale else 0.0)
    step = np.eye(4)
    step[:3, :3] = scale * rotation
    step[:3, 3] = centre + solution[3:6] - scale * rotation @ centre
    return step


def _icp(source: NDArray, source_normals: NDArray, target: FaceMesh, matrix: NDArray, *,
         iterations: int, trim: float, scale_bounds: tuple[float, float], exact: bool = True
         ) -> tuple[NDArray, float, float]:
    """Trimmed point-to-plane ICP (similarity); returns (matrix, truncated score mm, trimmed rms mm).

    Point-to-plane (Chen & Medioni 1992) lets the surfaces slide along each other, so it converges
    in a few iterations where point-to-point needs tens.
    """
    cap = 10.0
    allow_scale = scale_bounds[0] < scale_bounds[1]
    for _ in range(iterations):
        moved = geometry.transform_points(source, matrix)
        closest, distance, target_normals = _pairs(target, moved, exact)
        normals = geometry.transform_vectors(source_normals, matrix)
        agree = np.einsum("ij,ij->i", normals, target_normals) > 0.3
        if agree.sum() < 10:
            break
        limit = np.quantile(distance[agree], trim)
        keep = agree & (distance <= limit)
        step = _point_to_plane_step(moved[keep], closest[keep], target_normals[keep], allow_scale)
        new = step @ matrix
        scale = float(np.cbrt(np.linalg.det(new[:3, :3])))
        if not scale_bounds[0] <= scale <= scale_bounds[1]:
            clamped = float(np.clip(scale, *scale_bounds))
            new[:3, :3] *= clamped / scale
        change = np.abs(geometry.transform_points(source[::17], new) - moved[::17]).max()
        matrix = new
        if change < 0.02:
            break
    moved = geometry.transform_points(source, matrix)
    _, distance, target_normals = _pairs(target, moved, exact)
    normals = geometry.transform_vectors(source_normals, matrix)
    agree = np.einsum("ij,ij->i", normals, target_normals) > 0.3
    truncated = np.where(agree, np.minimum(distance, cap), cap)
    kept = np.sort(distance[agree])[: max(1, int(trim * agree.sum()))]
    return matrix, float(truncated.mean()), float(np.sqrt(np.mean(kept ** 2)))


def align_model(model_mesh: FaceMesh, model_landmarks, input_mesh: FaceMesh, *,
                pinned_pairs: tuple[ArrayLike, ArrayLike] | None = None, margin_mm: float = 15.0,
                spacing_mm: float = 4.0, trim: float = 0.7, iterations: int = 20,
                max_scale_change: float = 0.25, rolls_deg: ArrayLike = (0.0, 90.0, 180.0, 270.0)
                ) -> Alignment:
    """Similarity transform taking the model face (and its landmarks) onto the input scan.

    Parameters
    ----------
    model_mesh : FaceMesh
        The landmarked model, mm.
    model_landmarks : Landmarks
        Its landmarks (positions (k, 3) mm on `model_mesh`).
    input_mesh : FaceMesh
        The scan to landmark, mm, any pose and position.
    pinned_pairs : ((p, 3), (p, 3)) float, optional
        Model positions and the input positions they must map to (pinned landmarks); with
        p >= 3 their similarity fit is the ICP start.
    margin_mm : float
        Model vertices within this distance of a landmark make the face region that is fitted.
    spacing_mm : float
        Sample spacing of the face region for the fine ICP (the coarse stage uses twice this).
    trim : float
        Fraction of the closest pairs kept per ICP iteration.
    iterations : int
        Fine ICP iterations (the coarse stage runs 8 per start).
    max_scale_change : float
        Bound on the relative size difference of the two faces.
    rolls_deg : sequence of float
        Rolls about the facing axis tried as coarse starts.

    Returns
    -------
    Alignment
    """
    positions = np.asarray(model_landmarks.positions, dtype=np.float64)
    region = face_region_mask(model_mesh, positions, margin_mm=margin_mm)
    if region.sum() < 30:
        raise LandmarkFitError("fewer than 30 model vertices lie near the model landmarks: do the "
                               "landmarks belong to this model mesh (unit, frame)?")
    region_index = np.flatnonzero(region)
    normals = model_mesh.vertex_normals
    fine = region_index[_thin(model_mesh.vertices[region_index], spacing_mm)]
    coarse = region_index[_thin(model_mesh.vertices[region_index], 3.0 * spacing_mm)]
    bounds = (1.0 / (1.0 + max_scale_change), 1.0 + max_scale_change)

    starts: list[NDArray] = []
    if pinned_pairs is not None and len(pinned_pairs[0]) >= 3:
        fit = geometry.similarity_align(pinned_pairs[0], pinned_pairs[1], allow_scale=True)
        scale = float(np.clip(fit.scale, *bounds))
        starts.append(_matrix(fit.rotation, scale, np.asarray(pinned_pairs[1]).mean(axis=0)
                              - scale * fit.rotation @ np.asarray(pinned_pairs[0]).mean(axis=0)))
    else:
        starts = _coarse_starts(model_mesh, model_landmarks, input_mesh, region, rolls_deg)

    if len(starts) == 1:
        best_index = [0]
        coarse_results = [(starts[0], 0.0, 0.0)]
    else:
        coarse_results = [_icp(model_mesh.vertices[coarse], normals[coarse], input_mesh, m,
                               iterations=8, trim=trim, scale_bounds=(1.0, 1.0), exact=False)
                          for m in starts]
        scores = np.array([r[1] for r in coarse_results])
        order = np.argsort(scores)
        # Refine the runner-up too only when the coarse stage could not separate them.
        best_index = list(order[:2]) if scores[order[1]] < 1.15 * scores[order[0]] else [order[0]]
    refined = []
    for i in best_index:
        matrix, score, rms = _icp(model_mesh.vertices[fine], normals[fine], input_mesh, coarse_results[i][0],
                                  iterations=iterations, trim=trim, scale_bounds=bounds)
        refined.append((score, int(i), matrix, rms))
    score, winner, matrix, rms = min(refined, key=lambda r: r[0])
    moved = geometry.transform_points(model_mesh.vertices[fine], matrix)
    inliers = float((input_mesh.closest_points(moved).distance_mm <= 3.0).mean())
    scale = float(np.cbrt(np.linalg.det(matrix[:3, :3])))
    return Alignment(matrix, scale, rms, inliers, -1 if pinned_pairs is not None and len(starts) == 1
                     and len(pinned_pairs[0]) >= 3 else winner)


def _forward_point(mesh: FaceMesh, forward: NDArray) -> NDArray[np.float64]:
    """Median of the 5 vertices farthest along `forward` among those facing it (the nose tip)."""
    facing = mesh.vertex_normals @ forward > 0.3
    candidates = mesh.vertices[facing] if facing.sum() > 10 else mesh.vertices
    return np.median(candidates[np.argsort(candidates @ forward)[-5:]], axis=0)


def _forward_near(mesh: FaceMesh, centre: NDArray, radius_mm: float) -> NDArray[np.float64]:
    """Area-weighted mean normal of the faces within `radius_mm` of `centre`."""
    face_centres = mesh.vertices[mesh.faces].mean(axis=1)
    near = np.linalg.norm(face_centres - centre, axis=1) <= radius_mm
    return _mean_normal(mesh, near if near.sum() >= 10 else None)


def _coarse_starts(model_mesh: FaceMesh, model_landmarks, input_mesh: FaceMesh, region: NDArray,
                   rolls_deg: ArrayLike) -> list[NDArray]:
    """Rigid starts: nose tip on nose tip, facing directions aligned, rolls and tilts about them."""
    positions = np.asarray(model_landmarks.positions, dtype=np.float64)
    names = tuple(model_landmarks.names)
    face_mask = region[model_mesh.faces].all(axis=1)
    if _NOSE_TIP in names:
        model_tip = positions[names.index(_NOSE_TIP)]
    else:
        model_tip = _forward_point(model_mesh, _mean_normal(model_mesh, face_mask))
    # Facing direction = mean normal of the central face (a ball round the nose tip): the same
    # definition on both meshes, so neck, hair or a missing chin bias neither.
    model_forward = _forward_near(model_mesh, model_tip, _CENTRAL_RADIUS_MM)
    input_forward = _mean_normal(input_mesh)
    for _ in range(3):
        input_tip = _forward_point(input_mesh, input_forward)
        input_forward = _forward_near(input_mesh, input_tip, _CENTRAL_RADIUS_MM)
    input_tip = _forward_point(input_mesh, input_forward)
    model_up = _model_up(names, positions)
    if model_up is None:   # custom scheme: principal axis of the landmarks; rolls fix its sign
        centred = positions - positions.mean(axis=0)
        model_up = np.linalg.svd(centred, full_matrices=False)[2][0]
    model_frame = _frame(model_forward, model_up)
    input_frame = _frame(input_forward, model_up)
    starts = []
    for roll in np.asarray(rolls_deg, dtype=np.float64):
        for tilt in _TILTS_DEG:
            local = Rotation.from_euler("zxy", [roll, tilt[0], tilt[1]], degrees=True).as_matrix()
            rotation = input_frame @ local @ model_frame.T
            starts.append(_matrix(rotation, 1.0, input_tip - rotation @ model_tip))
    return starts
