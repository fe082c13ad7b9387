"""Pre-alignment of a landmarked model face onto an input scan: similarity, then non-rigid.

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
   against the nearest input vertices (``exact=True``: exact closest surface points).

With three or more pinned landmarks the similarity between the model's and the pinned positions
is the only start.

Then :func:`deform_model` bends the aligned model face onto the input: an embedded deformation
field (translations on nodes 10 mm apart, Gaussian weights) fitted by point-to-plane pairs in
both directions (model samples -> nearest input vertices, input samples -> nearest model samples)
with a bending penalty on the node graph relaxed from stiff to soft (30, 10, 3, 1, 0.3, 0.1; 2
iterations each) and sparse solves; ~0.35 s for ~270 nodes and ~1000 samples each way.
The field is cut along the model's lip seam (:func:`lip_seam`: nodes above the line between the
lips do not move points below it, and the bending term does not tie them across), and starts from
the jaw rotation (0-20 deg about a hinge ~85 mm behind and ~25 mm above the mouth) that best fits
the model's lower face to the input (capped nearest-point distances both ways): a closed model
mouth then follows an input whose jaw hangs open instead of locking its lower lip onto the
input's upper lip (or teeth). Measured on the tuning database (seed 1, 6 subjects, protocols
II + III, the deformation's landmarks alone): 0.80 % mismatch / 1.87 mm without the cut and the jaw
start, 0.37 % / 1.76 mm with them; II surprise (jaw drops of 13-20 mm) 5.1 % -> 0.3 %, inner lips
2.71 -> 2.04 mm. The translation fitted after each rotation is what makes the jaw start pick the
right opening when the hinge guess is off: on a person of seed 3 whose jaw drops 26 mm the
rotation alone chose 0 deg (lower lip 35-40 mm off); with it 7.5 deg (lower lip ~1.5 mm). On synthetic ICT scans
(4 subjects, protocols II + III) the landmarks it carries have 1.98 mm mean error against ~3.5 mm
for the similarity alone. Measured on the menpo3d pair (template -> james, 6.8 % size difference) and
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
# Turns of the facing direction away from the input's mean normal (about the frame's up axis,
# after each roll): a profile-ish scan (the camera 45-70 deg to one side) looks along its mean
# normal, its face does not, and its nose at the silhouette is no protruding nose-tip candidate
# (:mod:`facereg.landmarks.init`). The nose tip of each turned start is the input's farthest
# point along the turned facing direction.
_TURNS_DEG = (-65.0, -45.0, -25.0, 25.0, 45.0, 65.0)


class Alignment(NamedTuple):
    matrix: NDArray[np.float64]   # (4, 4) similarity taking model coordinates to the input frame
    scale: float                  # its uniform scale (input size / model size)
    rms_mm: float                 # RMS distance of the kept (trimmed) face samples after the fit
    inlier_fraction: float        # share of face samples within 3 mm of the input surface
    hypothesis: int               # index of the coarse start that won (-1: pinned start)
    score_mm: float = float("nan")  # mean capped (10 mm) distance of the face samples after the fit


def face_region_mask(mesh: FaceMesh, landmark_positions: ArrayLike, *, margin_mm: float = 15.0
                     ) -> NDArray[np.bool_]:
    """(n,) True for vertices within `margin_mm` of some landmark (k, 3) mm (read-only; once per
    mesh, landmarks and margin: :func:`facereg.landmarks.memo.memoised`)."""
    from facereg.landmarks.memo import memoised, points_key

    def compute():
        from scipy.spatial import cKDTree

        distance, _ = cKDTree(np.asarray(landmark_positions, dtype=np.float64)).query(mesh.vertices)
        return distance <= margin_mm

    return memoised(mesh, f"region:{margin_mm!r}:{points_key(landmark_positions)}", compute)


def in_box(points: NDArray, low: NDArray, high: NDArray) -> NDArray[np.bool_]:
    """(n,) True where ``low <= point <= high`` in every coordinate (points (n, 3)): the
    ``np.all(..., axis=1)`` of the comparisons, column by column (~4x cheaper)."""
    inside = (points >= low) & (points <= high)
    return inside[:, 0] & inside[:, 1] & inside[:, 2]


def _thin(points: NDArray, spacing: float) -> NDArray[np.int64]:
    """One index per cubic cell of side `spacing` (the cell's point closest to its centre)."""
    # (column by column: the same minima and norms, ((x^2 + y^2) + z^2) as np.linalg.norm sums, ~4x cheaper)
    origin = np.array([points[:, 0].min(), points[:, 1].min(), points[:, 2].min()])
    cells = np.floor((points - origin) / spacing).astype(np.int64)
    centred = points - (origin + (cells + 0.5) * spacing)
    offset = np.sqrt((centred[:, 0] * centred[:, 0] + centred[:, 1] * centred[:, 1]) + centred[:, 2] * centred[:, 2])
    # One int64 key per cell in the (x, y, z) lexicographic order: a two-key sort instead of four.
    key = geometry.cell_keys(cells)
    # = np.lexsort((offset, key)) and the first of each cell, with a 1-D (radix) sort: per cell
    # the smallest offset, ties to the lowest index (the stable sort keeps indices ascending).
    order = np.argsort(key, kind="stable")
    sorted_key, sorted_offset = key[order], offset[order]
    start = np.ones(len(order), dtype=bool)
    start[1:] = sorted_key[1:] != sorted_key[:-1]
    group = np.cumsum(start) - 1
    hit = np.flatnonzero(sorted_offset == np.minimum.reduceat(sorted_offset, np.flatnonzero(start))[group])
    first = np.ones(len(hit), dtype=bool)
    first[1:] = group[hit[1:]] != group[hit[:-1]]
    return np.sort(order[hit[first]])


def thin_vertices(mesh: FaceMesh, spacing: float, subset: NDArray | None = None, *, subset_key: str = ""
                  ) -> NDArray[np.int64]:
    """``subset[_thin(mesh.vertices[subset], spacing)]`` (all vertices when `subset` is None),
    once per mesh, spacing and `subset_key` (which must name the subset)."""
    from facereg.landmarks.memo import memoised

    def compute():
        if subset is None:
            return _thin(mesh.vertices, spacing)
        return subset[_thin(mesh.vertices[subset], spacing)]

    return memoised(mesh, f"thin:{spacing!r}:{subset_key}", compute)


def _mean_normal(mesh: FaceMesh, face_mask: NDArray | None = None) -> NDArray[np.float64]:
    normals, areas = mesh.face_normals, mesh.face_areas
    if face_mask is not None:
        normals, areas = normals[face_mask], areas[face_mask]
    total = geometry.area_weighted_normal_sum(normals, areas)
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


def _model_up(names, positions: NDArray) -> NDArray[np.float64]:
    """Chin-to-brows direction of the landmarks; for a custom scheme (names do not tell) the
    landmarks' principal axis (its sign is arbitrary)."""
    upper = [i for i, n in enumerate(names) if n.startswith(_UPPER_GROUPS)]
    lower = [i for i, n in enumerate(names) if n.startswith(_LOWER_GROUPS)]
    if not upper or not lower:
        centred = positions - positions.mean(axis=0)
        return np.linalg.svd(centred, full_matrices=False)[2][0]
    return positions[upper].mean(axis=0) - positions[lower].mean(axis=0)


def face_frame(names, positions: ArrayLike, vertices: ArrayLike, faces: ArrayLike) -> NDArray[np.float64]:
    """(3, 3) rotation with columns right, up, forward of a face: forward its area-weighted mean
    normal (`vertices` (n, 3), `faces` (m, 3)), up from the chin towards the brows (landmarks
    `names`, `positions` (k, 3); the landmarks' main axis when the names do not tell)."""
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    weighted = geometry.face_normals_unnormalized(vertices, faces).sum(axis=0)
    forward = weighted / max(np.linalg.norm(weighted), 1e-12)
    positions = np.asarray(positions, dtype=np.float64)
    return _frame(forward, _model_up(names, positions))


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
    distance, index = target.kdtree.query(points, workers=geometry.query_workers(len(points)))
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
    solution = _least_squares(design, rhs)
    rotation = Rotation.from_rotvec(solution[:3]).as_matrix()
    scale = 1.0 + (solution[6] if allow_scale else 0.0)
    step = np.eye(4)
    step[:3, :3] = scale * rotation
    step[:3, 3] = centre + solution[3:6] - scale * rotation @ centre
    return step


def _least_squares(design: NDArray, rhs: NDArray) -> NDArray[np.float64]:
    """``np.linalg.lstsq(design, rhs)[0]`` for a tall, well-conditioned `design` (p, q) by its
    normal equations (~20x cheaper for p ~ 2000; equal to rounding); lstsq itself when the
    normal matrix is (nearly) singular (e.g. a plane: the minimum-norm solution)."""
    normal = design.T @ design
    eigenvalues = np.linalg.eigvalsh(normal)
    if eigenvalues[0] <= 1e-9 * max(eigenvalues[-1], 1e-300):
        return np.linalg.lstsq(design, rhs, rcond=None)[0]
    return np.linalg.solve(normal, design.T @ rhs)


def _icp(source: NDArray, source_normals: NDArray, target: FaceMesh, matrix: NDArray, *,
         iterations: int, trim: float, scale_bounds: tuple[float, float], exact: bool = True,
         distances: bool = False) -> tuple:
    """Trimmed point-to-plane ICP (similarity); returns (matrix, truncated score mm, trimmed rms mm)
    and, with `distances`, the final (s,) pair distances (mm) too.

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
        if not (np.isfinite(scale) and scale > 0.0):   # a collapsed or mirrored step (few pairs left): stop
            break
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
    rms = float(np.sqrt(np.mean(kept ** 2))) if len(kept) else float(cap)   # no normal agrees: as bad as the cap
    if distances:
        return matrix, float(truncated.mean()), rms, distance
    return matrix, float(truncated.mean()), rms


def rigid_steps(solution: NDArray, centre: NDArray) -> NDArray[np.float64]:
    """(h, 4, 4) small rigid motions x' = c + R(w) (x - c) + t from linearised point-to-plane
    solutions (h, 6) = (w rotation vector, t translation) about the centres c (h, 3) mm."""
    rotation = Rotation.from_rotvec(solution[:, :3]).as_matrix()
    step = np.tile(np.eye(4), (len(solution), 1, 1))
    step[:, :3, :3] = rotation
    step[:, :3, 3] = centre + solution[:, 3:] - np.einsum("hij,hj->hi", rotation, centre)
    return step


def _batch_icp(source: NDArray, source_normals: NDArray, target, starts: NDArray, *, iterations: int,
               trim: float, cap: float = 10.0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`_icp` rigid (scale fixed) against the nearest vertices of `target`, for every start
    (h, 4, 4) at once: one kd-tree query per iteration for the starts still moving, one batched
    6 x 6 solve; each start stops as its own loop would (fewer than 10 agreeing pairs, or a move
    below 0.02 mm). Returns the (h, 4, 4) matrices and (h,) truncated scores (mm), equal to the
    separate loops' to rounding."""
    matrices = np.array(starts, dtype=np.float64, copy=True).reshape(-1, 4, 4)
    s = len(source)
    probe = source[::17]

    def pairs(m):
        turn = m[:, :3, :3].transpose(0, 2, 1)
        moved = source @ turn + m[:, None, :3, 3]                                   # (a, s, 3)
        distance, index = target.kdtree.query(moved.reshape(-1, 3), workers=geometry.query_workers(moved.size // 3))
        normal = target.vertex_normals[index].reshape(moved.shape)
        agree = np.einsum("hsi,hsi->hs", geometry.normalize_rows(source_normals @ turn), normal) > 0.3
        return moved, distance.reshape(len(m), s), target.vertices[index].reshape(moved.shape), normal, agree

    active = np.arange(len(matrices))
    for _ in range(iterations):
        if not len(active):
            break
        m = matrices[active]
        moved, distance, closest, normal, agree = pairs(m)
        count = agree.sum(axis=1)
        going = count >= 10
        # np.quantile(distance[agree], trim) per start, in np.quantile's own arithmetic ("linear")
        ranked = np.sort(np.where(agree, distance, np.inf), axis=1)
        virtual = (np.maximum(count, 1) - 1) * trim
        lower = np.floor(virtual)
        gamma = virtual - lower
        rows = np.arange(len(m))
        lo = lower.astype(np.intp)
        a, b = ranked[rows, lo], ranked[rows, np.minimum(lo + 1, np.maximum(count - 1, 0))]
        a, b = np.where(going, a, 0.0), np.where(going, b, 0.0)   # (the stopped ones: no finite distances)
        diff = b - a
        limit = np.where(gamma >= 0.5, b - diff * (1 - gamma), a + diff * gamma)
        weight = (agree & (distance <= limit[:, None])).astype(np.float64)
        # _point_to_plane_step of the kept pairs (rigid)
        kept = np.maximum(weight.sum(axis=1), 1.0)
        centre = np.einsum("hs,hsi->hi", weight, moved) / kept[:, None]
        design = np.concatenate([np.cross(moved - centre[:, None], normal), normal], axis=2)   # (a, s, 6)
        rhs = -np.einsum("hsi,hsi->hs", moved - closest, normal)
        weighted = (design * weight[:, :, None]).transpose(0, 2, 1)
        gram = weighted @ design
        solution = np.zeros((len(m), 6))
        eigenvalues = np.linalg.eigvalsh(gram)
        solvable = going & (eigenvalues[:, 0] > 1e-9 * np.maximum(eigenvalues[:, -1], 1e-300))
        if solvable.any():
            solution[solvable] = np.linalg.solve(gram[solvable], (weighted[solvable] @ rhs[solvable, :, None]))[..., 0]
        for j in np.flatnonzero(going & ~solvable):   # (nearly) singular: lstsq's minimum-norm step
            use = weight[j] > 0
            solution[j] = np.linalg.lstsq(design[j][use], rhs[j][use], rcond=None)[0]
        new = rigid_steps(solution, centre) @ m
        scale = np.cbrt(np.linalg.det(new[:, :3, :3]))
        off = scale != 1.0
        new[off, :3, :3] /= scale[off, None, None]
        change = np.abs(probe @ new[:, :3, :3].transpose(0, 2, 1) + new[:, None, :3, 3]
                        - moved[:, ::17]).max(axis=(1, 2))
        matrices[active[going]] = new[going]
        active = active[going & (change >= 0.02)]
    _, distance, _, _, agree = pairs(matrices)
    return matrices, np.where(agree, np.minimum(distance, cap), cap).mean(axis=1)


def align_hypotheses(model_mesh: FaceMesh, model_landmarks, input_mesh: FaceMesh, *,
                     pinned_pairs: tuple[ArrayLike, ArrayLike] | None = None, margin_mm: float = 15.0,
                     spacing_mm: float = 4.0, trim: float = 0.7, max_scale_change: float = 0.25,
                     rolls_deg: ArrayLike = (0.0, 90.0, 180.0, 270.0), coarse_iterations: int = 8,
                     global_init: bool = True, keep: int = 8, count: int = 4) -> "AlignmentSearch":
    """The coarse stage of :func:`align_model`: up to `count` distinct rigid starts, best first.

    The starts are the facing-direction starts (:func:`_coarse_starts`) plus, with `global_init`,
    the nose-tip-candidate starts of :func:`facereg.landmarks.init.global_starts`; all are
    scored by :func:`facereg.landmarks.init.score_starts`, the best `keep` run the coarse rigid
    ICP, and the results closer than 10 mm (moved nose tip) and 15 deg are merged. Refine one
    with :meth:`AlignmentSearch.refine`.
    """
    from facereg.landmarks.init import ScoringTarget, batch_rigid_icp, global_starts, score_starts

    positions = np.asarray(model_landmarks.positions, dtype=np.float64)
    region = face_region_mask(model_mesh, positions, margin_mm=margin_mm)
    if region.sum() < 30:
        raise LandmarkFitError("fewer than 30 model vertices lie near the model landmarks: do the "
                               "landmarks belong to this model mesh (unit, frame)?")
    region_index = np.flatnonzero(region)
    normals = model_mesh.vertex_normals
    from facereg.landmarks.memo import points_key

    region_key = f"region:{margin_mm!r}:{points_key(positions)}"
    fine = thin_vertices(model_mesh, spacing_mm, region_index, subset_key=region_key)
    coarse = thin_vertices(model_mesh, 3.0 * spacing_mm, region_index, subset_key=region_key)
    bounds = (1.0 / (1.0 + max_scale_change), 1.0 + max_scale_change)
    search = AlignmentSearch(model_mesh, input_mesh, fine, bounds, trim, [], pinned=False)

    if pinned_pairs is not None and len(pinned_pairs[0]) >= 3:
        fit = geometry.similarity_align(pinned_pairs[0], pinned_pairs[1], allow_scale=True)
        scale = float(np.clip(fit.scale, *bounds))
        search.starts.append((_matrix(fit.rotation, scale, np.asarray(pinned_pairs[1]).mean(axis=0)
                                      - scale * fit.rotation @ np.asarray(pinned_pairs[0]).mean(axis=0)), 0.0, -1))
        search.pinned = True
        return search
    thinned = ScoringTarget(input_mesh)
    starts = list(_coarse_starts(model_mesh, model_landmarks, input_mesh, region, rolls_deg, sample=thinned))
    group = [-1] * len(starts)
    if global_init:
        nose_starts, nose_group = global_starts(model_mesh, model_landmarks, input_mesh, region)
        starts += list(nose_starts)
        group += list(nose_group)
    if not starts:   # no facing direction, nothing protrudes (e.g. a closed convex solid)
        return search
    starts, group = np.asarray(starts), np.asarray(group)
    starts = batch_rigid_icp(model_mesh.vertices[coarse], normals[coarse], thinned, starts)
    prescore = score_starts(model_mesh.vertices[coarse], normals[coarse], thinned, starts)
    tip = positions[np.argmin(np.linalg.norm(positions - positions.mean(axis=0), axis=1))]
    # The best `keep` overall and the best roll of every nose candidate: a start 10 deg off in roll
    # scores worse before the ICP than a smooth scalp patch does, and wins after it.
    order = np.argsort(prescore, kind="stable")
    chosen = list(order[:keep])
    for g in np.unique(group[group >= 0]):
        best = order[group[order] == g][0]
        if best not in chosen:
            chosen.append(best)
    matrices, scores = _batch_icp(model_mesh.vertices[coarse], normals[coarse], thinned, starts[chosen],
                                  iterations=coarse_iterations, trim=trim)
    results = [(matrix, float(score), int(i)) for matrix, score, i in zip(matrices, scores, chosen)]
    results.sort(key=lambda r: r[1])
    for matrix, score, i in results:
        moved_tip = geometry.transform_points(tip[None], matrix)[0]
        duplicate = False
        for other, _, _ in search.starts:
            angle = np.degrees(Rotation.from_matrix(matrix[:3, :3] @ other[:3, :3].T).magnitude())
            if np.linalg.norm(moved_tip - geometry.transform_points(tip[None], other)[0]) < 10.0 and angle < 15.0:
                duplicate = True
                break
        if not duplicate:
            search.starts.append((matrix, score, i))
        if len(search.starts) == count:
            break
    return search


class AlignmentSearch:
    """Distinct coarse rigid starts (best first) and the fine refinement of any of them."""

    def __init__(self, model_mesh, input_mesh, fine, bounds, trim, starts, *, pinned):
        self.model_mesh, self.input_mesh, self.fine = model_mesh, input_mesh, fine
        self.bounds, self.trim, self.starts, self.pinned = bounds, trim, starts, pinned

    def __len__(self) -> int:
        return len(self.starts)

    def refine(self, which: int = 0, *, iterations: int = 20, exact: bool = False) -> Alignment:
        """The similarity ICP from start `which` (see :func:`align_model`)."""
        model, target = self.model_mesh, self.input_mesh
        source, source_normals = model.vertices[self.fine], model.vertex_normals[self.fine]
        start, _, hypothesis = self.starts[which]
        matrix, score, rms, distance = _icp(source, source_normals, target, start, iterations=iterations,
                                            trim=self.trim, scale_bounds=self.bounds, exact=exact, distances=True)
        inliers = float((distance <= 3.0).mean())   # the final pairs: those of the returned matrix
        scale = float(np.cbrt(np.linalg.det(matrix[:3, :3])))
        return Alignment(matrix, scale, rms, inliers, -1 if self.pinned else hypothesis, score)


def align_model(model_mesh: FaceMesh, model_landmarks, input_mesh: FaceMesh, *,
                pinned_pairs: tuple[ArrayLike, ArrayLike] | None = None, margin_mm: float = 15.0,
                spacing_mm: float = 4.0, trim: float = 0.7, iterations: int = 20,
                max_scale_change: float = 0.25, rolls_deg: ArrayLike = (0.0, 90.0, 180.0, 270.0),
                coarse_iterations: int = 8, exact: bool = False, global_init: bool = True) -> Alignment:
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
        Sample spacing of the face region for the fine ICP (the coarse stage uses three times this).
    trim : float
        Fraction of the closest pairs kept per ICP iteration.
    iterations : int
        Fine ICP iterations.
    coarse_iterations : int
        Rigid ICP iterations per coarse start.
    exact : bool
        Pair the fine stage with exact closest surface points (AABB tree) instead of the nearest
        input vertices and their normals (point-to-plane makes the two agree to a fraction of the
        vertex spacing on a dense scan; the non-rigid stage follows anyway).
    max_scale_change : float
        Bound on the relative size difference of the two faces.
    rolls_deg : sequence of float
        Rolls about the facing axis tried as coarse starts.
    global_init : bool
        Add the pose- and framing-independent nose-tip starts (:mod:`facereg.landmarks.init`).

    Returns
    -------
    Alignment
    """
    search = align_hypotheses(model_mesh, model_landmarks, input_mesh, pinned_pairs=pinned_pairs,
                              margin_mm=margin_mm, spacing_mm=spacing_mm, trim=trim,
                              max_scale_change=max_scale_change, rolls_deg=rolls_deg,
                              coarse_iterations=coarse_iterations, global_init=global_init, count=2)
    refined = [search.refine(0, iterations=iterations, exact=exact)]
    # Refine the runner-up too only when the coarse stage could not separate them.
    if len(search) > 1 and search.starts[1][1] < 1.15 * search.starts[0][1]:
        refined.append(search.refine(1, iterations=iterations, exact=exact))
    return min(refined, key=lambda a: a.score_mm)


def _forward_point(mesh: FaceMesh, forward: NDArray) -> NDArray[np.float64]:
    """Median of the 5 vertices farthest along `forward` among those facing it (the nose tip)."""
    facing = mesh.vertex_normals @ forward > 0.3
    along = mesh.vertices @ forward
    if facing.sum() > 10:   # (the others out of the running, without copying the facing vertices)
        along = np.where(facing, along, -np.inf)
    # the 5 largest (the median does not depend on their order): a partition, not a sort
    top = np.argpartition(along, len(along) - 5)[-5:] if len(along) > 5 else np.arange(len(along))
    return np.median(mesh.vertices[top], axis=0)


def _face_centres(mesh: FaceMesh) -> NDArray[np.float64]:
    """(m, 3) the faces' centroids: ``vertices[faces].mean(axis=1)``, the same sums (corner 0 +
    corner 1, + corner 2, / 3) column by column (~3x cheaper)."""
    corner = mesh.faces
    vertices = mesh.vertices
    return (vertices[corner[:, 0]] + vertices[corner[:, 1]] + vertices[corner[:, 2]]) / 3


def _forward_near(mesh: FaceMesh, centre: NDArray, radius_mm: float, face_centres: NDArray | None = None
                  ) -> NDArray[np.float64]:
    """Area-weighted mean normal of the faces within `radius_mm` of `centre` (`face_centres`
    (m, 3): the faces' centroids, computed when not given)."""
    if face_centres is None:
        face_centres = _face_centres(mesh)
    offset = face_centres - centre
    near = np.einsum("ij,ij->i", offset, offset) <= radius_mm ** 2
    return _mean_normal(mesh, near if near.sum() >= 10 else None)


def _coarse_starts(model_mesh: FaceMesh, model_landmarks, input_mesh: FaceMesh, region: NDArray,
                   rolls_deg: ArrayLike, turns_deg: ArrayLike = _TURNS_DEG, sample=None) -> list[NDArray]:
    """Rigid starts: nose tip on nose tip, facing directions aligned, rolls and tilts about them,
    and the facing direction turned by `turns_deg` from the input's (profile-ish scans; their nose
    tips from `sample`, an :class:`facereg.landmarks.init.ScoringTarget` of the input, made when
    not given)."""
    positions = np.asarray(model_landmarks.positions, dtype=np.float64)
    names = tuple(model_landmarks.names)
    face_mask = region[model_mesh.faces].all(axis=1)
    if _NOSE_TIP in names:
        model_tip = positions[names.index(_NOSE_TIP)]
    else:
        model_tip = _forward_point(model_mesh, _mean_normal(model_mesh, face_mask))
    # Facing direction = mean normal of the central face (a ball round the nose tip): the same
    # definition on both meshes, so neck, hair or a missing chin bias neither.
    from facereg.landmarks.memo import memoised, points_key

    model_forward = memoised(model_mesh, f"forward:{_CENTRAL_RADIUS_MM!r}:{points_key(model_tip)}",
                             lambda: _forward_near(model_mesh, model_tip, _CENTRAL_RADIUS_MM))
    try:
        input_forward = _mean_normal(input_mesh)
        centres = _face_centres(input_mesh)
        for _ in range(3):
            input_tip = _forward_point(input_mesh, input_forward)
            input_forward = _forward_near(input_mesh, input_tip, _CENTRAL_RADIUS_MM, centres)
    except LandmarkFitError:   # a closed head: its normals cancel; the nose-tip starts remain
        return []
    input_tip = _forward_point(input_mesh, input_forward)
    model_up = _model_up(names, positions)   # custom scheme: principal axis; rolls fix its sign
    model_frame = _frame(model_forward, model_up)
    input_frame = _frame(input_forward, model_up)
    starts = []
    for roll in np.asarray(rolls_deg, dtype=np.float64):
        for tilt in _TILTS_DEG:
            local = Rotation.from_euler("zxy", [roll, tilt[0], tilt[1]], degrees=True).as_matrix()
            rotation = input_frame @ local @ model_frame.T
            starts.append(_matrix(rotation, 1.0, input_tip - rotation @ model_tip))
    turned = [input_frame @ Rotation.from_euler("zxy", [roll, 0.0, turn], degrees=True).as_matrix() @ model_frame.T
              for roll in np.asarray(rolls_deg, dtype=np.float64) for turn in turns_deg]
    if turned:
        # their nose tips on the input thinned to 3 mm (one batched query instead of one pass
        # over every vertex per direction; the coarse ICP absorbs the few mm)
        if sample is None:
            from facereg.landmarks.init import ScoringTarget

            sample = ScoringTarget(input_mesh)
        directions = np.stack([rotation @ model_forward for rotation in turned])
        tips = _forward_points(sample.points, sample.normals, directions)
        starts += [_matrix(rotation, 1.0, tip - rotation @ model_tip) for rotation, tip in zip(turned, tips)]
    return starts


def _forward_points(points: NDArray, normals: NDArray, directions: NDArray) -> NDArray[np.float64]:
    """(d, 3) :func:`_forward_point` of the points (n, 3) with `normals` for each of the unit
    `directions` (d, 3) at once."""
    along = points @ directions.T                              # (n, d)
    facing = normals @ directions.T > 0.3
    enough = facing.sum(axis=0) > 10
    along = np.where(facing | ~enough[None, :], along, -np.inf)
    top = np.argpartition(-along, min(4, len(points) - 1), axis=0)[:5]     # (5, d)
    return np.median(points[top], axis=0)


# ----- non-rigid pre-alignment -------------------------------------------------------------------

class LipSeam(NamedTuple):
    """The line between the lips, across which the deformation field is cut (input frame, mm).

    A point is *above* (+1) or *below* (-1) the seam when it lies between the mouth corners
    (measured along the corner-to-corner axis) on that side of the seam polyline; beyond the
    corners it is on neither (0), so the field stays whole around the mouth corners.
    """

    left: NDArray[np.float64]        # (3,) mouth corner (iBUG 48)
    axis: NDArray[np.float64]        # (3,) unit vector from the left to the right corner
    width_mm: float                  # corner-to-corner distance
    up: NDArray[np.float64]          # (3,) unit vector, perpendicular to `axis`, towards the nose
    seam_t: NDArray[np.float64]      # (m,) seam points' position along the axis, 0..1, increasing
    seam_height: NDArray[np.float64]  # (m,) their height along `up` relative to the left corner

    def _coordinates(self, points: ArrayLike) -> tuple[NDArray, NDArray]:
        """(p,) position along the corner axis (0..1 between the corners) and (p,) height above the
        seam, mm (beyond the corners: above the nearer corner's seam height)."""
        offset = np.asarray(points, dtype=np.float64).reshape(-1, 3) - self.left
        t = offset @ self.axis / self.width_mm
        return t, offset @ self.up - np.interp(np.clip(t, 0.0, 1.0), self.seam_t, self.seam_height)

    def side(self, points: ArrayLike) -> NDArray[np.int8]:
        """(p,) +1 above the seam, -1 below, 0 beyond the mouth corners."""
        t, height = self._coordinates(points)
        inside = (t > 0.0) & (t < 1.0)
        return np.where(inside, np.sign(height), 0).astype(np.int8)

    def jaw_weight(self, points: ArrayLike, *, fade_mm: float = 20.0) -> NDArray[np.float64]:
        """(p,) how much each point moves with the lower jaw: 1 below the seam between the mouth
        corners, fading to 0 over `fade_mm` beyond them (below the corners' height), 0 above."""
        t, height = self._coordinates(points)
        beyond_mm = np.maximum(np.maximum(-t, t - 1.0), 0.0) * self.width_mm
        return np.where(height < 0.0, np.clip(1.0 - beyond_mm / fade_mm, 0.0, 1.0), 0.0)


# Landmark names (iBUG 68) that define the seam and that lie on each lip: the upper and lower
# inner lip (or, without them, outer lip) points are averaged pairwise into the seam.
_MOUTH_CORNERS = ("lip_outer_00", "lip_outer_06")
_SEAM_PAIRS = ((("lip_inner_1", "lip_inner_7"), ("lip_inner_2", "lip_inner_6"), ("lip_inner_3", "lip_inner_5")),
               (("lip_outer_01", "lip_outer_11"), ("lip_outer_02", "lip_outer_10"), ("lip_outer_03", "lip_outer_09"),
                ("lip_outer_04", "lip_outer_08"), ("lip_outer_05", "lip_outer_07")))
_UPPER_LIP = ("lip_outer_01", "lip_outer_02", "lip_outer_03", "lip_outer_04", "lip_outer_05",
              "lip_inner_1", "lip_inner_2", "lip_inner_3")
_LOWER_LIP = ("lip_outer_07", "lip_outer_08", "lip_outer_09", "lip_outer_10", "lip_outer_11",
              "lip_inner_5", "lip_inner_6", "lip_inner_7")


def lip_seam(names, positions: ArrayLike) -> LipSeam | None:
    """The lip seam from landmarks `names` with `positions` (k, 3) mm, or None when the scheme
    lacks the mouth corners, a lip pair or the nose tip (then the field is not cut)."""
    index = {name: i for i, name in enumerate(names)}
    positions = np.asarray(positions, dtype=np.float64)
    if not all(n in index for n in (*_MOUTH_CORNERS, _NOSE_TIP)):
        return None
    pairs = next((p for p in _SEAM_PAIRS if all(a in index and b in index for a, b in p)), None)
    if pairs is None:
        return None
    left, right = positions[index[_MOUTH_CORNERS[0]]], positions[index[_MOUTH_CORNERS[1]]]
    width = float(np.linalg.norm(right - left))
    if width < 1e-6:
        return None
    axis = (right - left) / width
    up = positions[index[_NOSE_TIP]] - 0.5 * (left + right)
    up = up - (up @ axis) * axis
    if np.linalg.norm(up) < 1e-6:
        return None
    up = up / np.linalg.norm(up)
    middle = np.array([0.5 * (positions[index[a]] + positions[index[b]]) for a, b in pairs])
    t = np.concatenate([[0.0], (middle - left) @ axis / width, [1.0]])
    height = np.concatenate([[0.0], (middle - left) @ up, [(right - left) @ up]])
    order = np.argsort(t)
    return LipSeam(left, axis, width, up, t[order], height[order])


def landmark_sides(names, positions: ArrayLike, seam: LipSeam | None) -> NDArray[np.int8] | None:
    """(k,) side of each landmark: the lip points by name (a closed mouth puts the upper and lower
    inner lips on the seam itself), the others by position."""
    if seam is None:
        return None
    sides = seam.side(positions)
    for i, name in enumerate(names):
        if name in _UPPER_LIP:
            sides[i] = 1
        elif name in _LOWER_LIP:
            sides[i] = -1
        elif name in _MOUTH_CORNERS or name in ("lip_inner_0", "lip_inner_4"):
            sides[i] = 0
    return sides


class Deformation(NamedTuple):
    """A smooth displacement field d(x) = sum_j w_j(x) t_j over embedded nodes (input frame, mm)."""

    nodes: NDArray[np.float64]          # (N, 3) node positions (model after the similarity)
    translations: NDArray[np.float64]   # (N, 3) node displacements, mm
    sigma_mm: float                     # Gaussian width of the node weights
    rms_mm: float                       # RMS point-to-plane residual of the kept model samples at the end
    inlier_fraction: float              # share of model face samples paired with the input at the end
    seam: LipSeam | None = None         # the field is cut here (nodes above do not move points below)
    node_sides: NDArray[np.int8] | None = None   # (N,) each node's side of the seam
    jaw_opening_deg: float = 0.0        # the jaw rotation the fit started from (see deform_model)
    stage_translations: tuple = ()      # (N, 3) node displacements at the start (the jaw opening) and
    #                                     at the end of each stiffness stage

    def displace(self, points: ArrayLike, *, sides: ArrayLike | None = None, stage: int | None = None
                 ) -> NDArray[np.float64]:
        """Points (k, 3) moved by the field; `sides` (k,) overrides their side of the lip seam
        (see :func:`landmark_sides`); `stage` uses the field as it was at the start (0) or at the end
        of stiffness stage `stage` (1, 2, ...: ``stage_translations``) instead of the final one."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if self.seam is not None and sides is None:
            sides = self.seam.side(points)
        index, weight = _node_weights(self.nodes, points, self.sigma_mm, point_sides=sides,
                                      node_sides=self.node_sides)
        translations = self.translations if stage is None else self.stage_translations[stage]
        return points + np.einsum("pk,pkd->pd", weight, translations[index])


def _node_weights(nodes: NDArray, points: NDArray, sigma: float, k: int = 8, *,
                  point_sides: NDArray | None = None, node_sides: NDArray | None = None
                  ) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """Indices (p, k) of the `k` nearest nodes of each point and their normalised Gaussian weights.

    With sides (lip seam), nodes on the other side of the seam from a point get no weight (unless
    all of its nodes are there)."""
    from scipy.spatial import cKDTree

    k = int(min(k, len(nodes)))
    distance, index = cKDTree(nodes).query(points, k=k, workers=geometry.query_workers(len(points)))
    distance, index = distance.reshape(len(points), k), index.reshape(len(points), k)
    # Relative to the nearest node: a point far from every node still gets finite weights.
    weight = np.exp(-0.5 * ((distance ** 2 - distance[:, :1] ** 2) / sigma ** 2))
    if point_sides is not None and node_sides is not None:
        across = (np.asarray(point_sides)[:, None] * node_sides[index]) < 0
        cut = np.where(across, 0.0, weight)
        whole = cut.sum(axis=1) > 1e-9
        weight = np.where(whole[:, None], cut, weight)
    return index, weight / weight.sum(axis=1, keepdims=True)


def _node_laplacian(nodes: NDArray, k: int = 8, *, node_sides: NDArray | None = None):
    """(N, N) sparse uniform graph Laplacian I - D^-1 A over the symmetrised k-nearest-node graph
    (without the edges across the lip seam when `node_sides` are given)."""
    import scipy.sparse
    from scipy.spatial import cKDTree

    n = len(nodes)
    k = int(min(k + 1, n))
    _, index = cKDTree(nodes).query(nodes, k=k)
    rows = np.repeat(np.arange(n), k - 1)
    adjacency = scipy.sparse.coo_matrix((np.ones(rows.size), (rows, index[:, 1:].ravel())), shape=(n, n)).tocsr()
    adjacency = ((adjacency + adjacency.T) > 0).astype(np.float64).tocoo()
    if node_sides is not None:
        keep = node_sides[adjacency.row] * node_sides[adjacency.col] >= 0
        adjacency = scipy.sparse.coo_matrix((adjacency.data[keep], (adjacency.row[keep], adjacency.col[keep])),
                                            shape=(n, n))
    return geometry.uniform_laplacian(adjacency.tocsr())


def _field_rows(index: NDArray, weight: NDArray, vectors: NDArray | None, n_nodes: int):
    """Sparse (p, 3N) rows of sum_j w_j (v . t_j) (vectors (p, 3)), or (3p, 3N) of sum_j w_j t_j."""
    import scipy.sparse

    p, k = index.shape
    # Built in CSR form directly, each row's columns ascending (the nodes of a point are distinct):
    # the same matrix as from (row, col) triplets, without their sort.
    by_node = np.argsort(index, axis=1, kind="stable")
    index, weight = np.take_along_axis(index, by_node, axis=1), np.take_along_axis(weight, by_node, axis=1)
    if vectors is not None:
        cols = (3 * index[:, :, None] + np.arange(3)).reshape(p, 3 * k)
        values = (weight[:, :, None] * vectors[:, None, :]).reshape(p, 3 * k)
        return scipy.sparse.csr_matrix((values.ravel(), cols.ravel(), np.arange(0, 3 * k * p + 1, 3 * k)),
                                       shape=(p, 3 * n_nodes))
    # row 3 i + d: the nodes' coordinate d
    cols = (3 * index[:, None, :] + np.arange(3)[None, :, None]).reshape(3 * p, k)
    values = np.broadcast_to(weight[:, None, :], (p, 3, k)).reshape(3 * p, k)
    return scipy.sparse.csr_matrix((values.ravel(), cols.ravel(), np.arange(0, k * 3 * p + 1, k)),
                                   shape=(3 * p, 3 * n_nodes))


_JAW_ANGLES_DEG = np.arange(0.0, 22.5, 2.5)
_JAW_HINGE_MM = (25.0, 85.0)   # the jaw's hinge: above and behind the mouth centre (~condyles)


class _JawFrame(NamedTuple):
    hinge: NDArray      # (3,) the jaw's hinge point, mm
    axis: NDArray       # (3,) the rotation axis that opens the jaw (moves the lower lip away from the nose)
    weight: NDArray     # (s,) how much each model sample moves with the jaw (LipSeam.jaw_weight)
    lower: NDArray      # (s,) bool, the samples of the lower face (weight > 0.5)
    probe: NDArray      # (q, 3) the input samples within 25 mm of the lower face
    limit: float        # the longest jaw slide fitted, mm


def _jaw_frame(seam: LipSeam, samples: NDArray, sample_normals: NDArray, input_samples: NDArray) -> _JawFrame:
    """Where :func:`_jaw_opening` turns the model's lower face: the hinge behind the mouth, the
    opening axis, the samples that move, and the input samples that score the fit."""
    from scipy.spatial import cKDTree

    # The face's frame at the mouth: across (corner to corner), forward (mean normal) and up.
    facing = sample_normals.mean(axis=0)
    facing = facing - (facing @ seam.axis) * seam.axis
    facing = facing / max(np.linalg.norm(facing), 1e-12)
    up = np.cross(facing, seam.axis)
    up = up if up @ seam.up > 0 else -up
    scale = seam.width_mm / 50.0    # hinge distances are for a 50 mm wide mouth
    centre = seam.left + 0.5 * seam.width_mm * seam.axis
    hinge = centre + scale * (_JAW_HINGE_MM[0] * up - _JAW_HINGE_MM[1] * facing)
    weight = seam.jaw_weight(samples)
    lower = weight > 0.5
    probe = np.zeros((0, 3))
    if lower.sum() >= 10:
        near_lower = np.isfinite(cKDTree(samples[lower]).query(input_samples, distance_upper_bound=25.0)[0])
        probe = input_samples[near_lower]
    # The opening direction: the rotation that moves the lower lip down (away from the nose).
    axis = seam.axis if np.cross(seam.axis, centre - hinge) @ up < 0 else -seam.axis
    return _JawFrame(hinge, axis, weight, lower, probe, 15.0 * scale)


def _jaw_opening(seam: LipSeam, samples: NDArray, sample_normals: NDArray, input_mesh: FaceMesh,
                 input_samples: NDArray, *, cap_mm: float = 10.0, iterations: int = 4
                 ) -> tuple[float, NDArray, NDArray, NDArray]:
    """The jaw motion that best fits the model's lower face to the input: the opening (deg), the
    hinge point, the axis and a translation (3,) mm.

    Each opening in `_JAW_ANGLES_DEG` rotates the samples below the seam (weighted by
    :meth:`LipSeam.jaw_weight`) about a hinge behind the mouth; a few trimmed point-to-plane
    steps then fit a translation of them (the hinge is a guess, and jaws also slide). The score
    is the capped nearest-point distance both ways (model lower face -> input, input near it ->
    model). Without it the closed model mouth locks onto the input's upper lip (or teeth) when the
    input's jaw hangs open.
    """
    from scipy.spatial import cKDTree

    frame = _jaw_frame(seam, samples, sample_normals, input_samples)
    none = (0.0, frame.hinge, seam.axis, np.zeros(3))
    if frame.lower.sum() < 10:
        return none
    hinge, axis, weight, lower, probe, limit = frame
    tree, vertices, normals = input_mesh.kdtree, input_mesh.vertices, input_mesh.vertex_normals
    # Every opening's iteration queries the input tree at once (each point's answer is its own:
    # the same as one query per opening, in 1/9 of the calls, large enough for the query threads).
    turned = [_rotate_about(samples, hinge, axis, angle, weight) for angle in _JAW_ANGLES_DEG]
    moving = [t[lower] for t in turned]
    shifts = [np.zeros(3) for _ in turned]
    rows = len(moving[0])

    def query_all(points: list) -> tuple[list, list]:
        distance, index = tree.query(np.concatenate(points), workers=geometry.query_workers(rows * len(points)))
        return ([distance[a * rows:(a + 1) * rows] for a in range(len(points))],
                [index[a * rows:(a + 1) * rows] for a in range(len(points))])

    for _ in range(iterations):
        distances, indices = query_all([m + shift for m, shift in zip(moving, shifts)])
        for a, (m, distance, index) in enumerate(zip(moving, distances, indices)):
            shift = shifts[a]
            residual = np.einsum("ij,ij->i", normals[index], vertices[index] - m - shift)
            keep = distance <= np.quantile(distance, 0.8)
            shift = shift + np.linalg.lstsq(normals[index[keep]], residual[keep], rcond=None)[0]
            length = np.linalg.norm(shift)
            if length > limit:
                shift *= limit / length
            shifts[a] = shift
    moved = [t + weight[:, None] * shift for t, shift in zip(turned, shifts)]
    forwards = query_all([m[lower] for m in moved])[0]
    best, best_score = none, np.inf
    for angle, m, shift, forward in zip(_JAW_ANGLES_DEG, moved, shifts, forwards):
        forward = np.minimum(forward, cap_mm).mean()
        backward = (np.minimum(cKDTree(m).query(probe, workers=geometry.query_workers(len(probe)))[0],
                               cap_mm).mean() if len(probe) else 0.0)
        if forward + backward < best_score - 1e-9:
            best, best_score = (float(angle), hinge, axis, shift), forward + backward
    return best


def _rotate_about(points: NDArray, hinge: NDArray, axis: NDArray, angle_deg: float, weight: NDArray) -> NDArray:
    """`points` (p, 3) rotated by `weight` (p,) x `angle_deg` about the line through `hinge` along `axis`."""
    if angle_deg == 0.0:
        return points.copy()
    turned = Rotation.from_rotvec(np.deg2rad(angle_deg) * axis).apply(points - hinge) + hinge
    return points + weight[:, None] * (turned - points)


def deform_model(model_mesh: FaceMesh, model_landmarks, input_mesh: FaceMesh, alignment: Alignment, *,
                 margin_mm: float = 15.0, sample_spacing_mm: float = 4.0, node_spacing_mm: float = 10.0,
                 stiffness: ArrayLike = (30.0, 10.0, 3.0, 1.0, 0.3, 0.1), iterations_per_stage: int = 2,
                 point_weight: float = 0.1, reverse_weight: float = 1.0,
                 max_distance_mm: ArrayLike = 10.0, anchors: tuple[ArrayLike, ArrayLike] | None = None,
                 anchor_weight: float = 30.0, cut_lips: bool = True, open_jaw: bool = True) -> Deformation:
    """Smooth non-rigid fit of the model's face onto the input, after the similarity `alignment`.

    An embedded deformation field (Sumner et al. 2007, translations only): nodes one per cell of
    `node_spacing_mm` over the model's face region, Gaussian weights (sigma = node spacing) over
    the 8 nearest nodes. Each iteration pairs the face samples (one per `sample_spacing_mm`) with
    their nearest input vertices, and input samples near the deformed face with their nearest
    model sample (`reverse_weight`: input surface the model lacks, e.g. an opened jaw, pulls the
    model), and solves the sparse linear least squares

        sum_pairs (n . (x + d(x) - q))^2 + point_weight |x + d(x) - q|^2 + stiffness * P / N * |L t|^2

    (point-to-plane data, a little point-to-point for tangential stability, bending of the node
    graph with L its Laplacian: affine fields are free), with pairs dropped when farther than
    `max_distance_mm` (one value or one per stage), when the normals disagree, or when the offset
    is mostly tangential (the nearest point is on a border or hole). The stiffness is relaxed
    stage by stage (coarse to fine, as in Amberg et al. 2007's optimal-step NICP).

    Parameters
    ----------
    model_mesh, model_landmarks, input_mesh
        As for :func:`align_model`.
    alignment : Alignment
        The similarity pre-alignment (model -> input).
    margin_mm : float
        Model vertices within this distance of a landmark are fitted.
    sample_spacing_mm, node_spacing_mm : float
        Spacing of the data samples (model and input) and of the deformation nodes.
    stiffness : sequence of float
        Bending weight per stage, relaxed from coarse to fine.
    iterations_per_stage : int
        Closest-point iterations per stage.
    point_weight, reverse_weight : float
        Weights of the point-to-point term and of the input -> model pairs.
    max_distance_mm : float or sequence of float
        Pairs farther apart are dropped (one value, or one per stage).
    anchors : ((p, 3), (p, 3)) float, optional
        Model points (already moved by `alignment`) that must go to given input points (pinned
        landmarks), each weighted like `anchor_weight` samples.
    cut_lips : bool
        Cut the field along the model's lip seam (:func:`lip_seam`, iBUG-named lip landmarks):
        nodes above the seam do not move points below it and the bending term does not tie them,
        so a closed model mouth can follow an opened one. Ignored when the scheme has no lips.
    open_jaw : bool
        With the seam, start from the jaw motion (a rotation of 0-20 deg about a hinge behind the
        mouth, then a fitted translation) that best fits the model's lower face to the input
        (:func:`_jaw_opening`).

    Returns
    -------
    Deformation
        The field in the input frame, applying to model points already moved by `alignment`.
    """
    import scipy.sparse
    import scipy.sparse.linalg
    from scipy.spatial import cKDTree

    positions = np.asarray(model_landmarks.positions, dtype=np.float64)
    region = np.flatnonzero(face_region_mask(model_mesh, positions, margin_mm=margin_mm))
    moved_vertices = geometry.transform_points(model_mesh.vertices[region], alignment.matrix)
    samples_index = _thin(moved_vertices, sample_spacing_mm)
    samples = moved_vertices[samples_index]
    sample_normals = geometry.normalize_rows(
        geometry.transform_vectors(model_mesh.vertex_normals[region[samples_index]], alignment.matrix))
    nodes = samples[_thin(samples, node_spacing_mm)]
    sigma = float(node_spacing_mm)
    names = tuple(getattr(model_landmarks, "names", ()))
    seam = lip_seam(names, geometry.transform_points(positions, alignment.matrix)) if cut_lips else None
    node_sides = None if seam is None else seam.side(nodes)
    sample_sides = None if seam is None else seam.side(samples)
    w_index, w_value = _node_weights(nodes, samples, sigma, point_sides=sample_sides, node_sides=node_sides)
    laplacian = _node_laplacian(nodes, node_sides=node_sides)
    n_nodes = len(nodes)
    bending = scipy.sparse.kron(laplacian.T @ laplacian, scipy.sparse.identity(3)).tocsr()
    regular = 1e-6 * scipy.sparse.identity(3 * n_nodes)
    translations = np.zeros((n_nodes, 3))
    input_vertices, input_normals = input_mesh.vertices, input_mesh.vertex_normals
    tree = input_mesh.kdtree
    # Input samples: the input thinned like the model, near the aligned model face.
    if reverse_weight > 0:
        # Only input vertices in the samples' bounding box + 20 mm can be within 20 mm of one.
        box = np.flatnonzero(in_box(input_vertices, samples.min(axis=0) - 20.0, samples.max(axis=0) + 20.0))
        near = box[np.isfinite(cKDTree(samples).query(input_vertices[box], distance_upper_bound=20.0,
                                                      workers=geometry.query_workers(len(box)))[0])]
        input_index = near[_thin(input_vertices[near], sample_spacing_mm)] if len(near) else near
    else:
        input_index = np.zeros(0, dtype=np.int64)
    input_samples, input_sample_normals = input_vertices[input_index], input_normals[input_index]
    jaw_deg = 0.0
    if seam is not None and open_jaw and reverse_weight > 0:
        jaw_deg, hinge, jaw_axis, jaw_shift = _jaw_opening(seam, samples, sample_normals, input_mesh,
                                                           input_samples)
        node_weight = seam.jaw_weight(nodes)
        translations = (_rotate_about(nodes, hinge, jaw_axis, jaw_deg, node_weight) - nodes
                        + node_weight[:, None] * jaw_shift)
    if anchors is not None and len(anchors[0]):
        anchor_source = np.asarray(anchors[0], dtype=np.float64).reshape(-1, 3)
        anchor_sides = None if seam is None else seam.side(anchor_source)
        anchor_rows = _field_rows(*_node_weights(nodes, anchor_source, sigma, point_sides=anchor_sides,
                                                 node_sides=node_sides), None, n_nodes)
        anchor_lhs = anchor_weight * (anchor_rows.T @ anchor_rows)
        anchor_rhs = anchor_weight * (anchor_rows.T @ (np.asarray(anchors[1], dtype=np.float64).reshape(-1, 3)
                                                       - anchor_source).ravel())
    else:
        anchor_lhs, anchor_rhs = None, None
    stages = np.asarray(stiffness, dtype=np.float64).ravel()
    limits = np.broadcast_to(np.asarray(max_distance_mm, dtype=np.float64), stages.shape)

    def usable(offset, distance, normal_a, normal_b):
        along = np.abs(np.einsum("ij,ij->i", offset, normal_b)) / np.maximum(distance, 1e-9)
        return (np.einsum("ij,ij->i", normal_a, normal_b) > 0.5) & ((along > 0.6) | (distance < 1.0))

    keep = np.ones(len(samples), dtype=bool)
    residual = np.zeros(len(samples))
    stage_translations = [translations]
    for stage, limit in zip(stages, limits):
        for _ in range(iterations_per_stage):
            current = samples + np.einsum("pk,pkd->pd", w_value, translations[w_index])
            # Forward pairs: model sample -> nearest input vertex.
            distance, index = tree.query(current, distance_upper_bound=limit,
                                         workers=geometry.query_workers(len(current)))
            found = np.isfinite(distance)
            index = np.where(found, index, 0)
            target, normal = input_vertices[index], input_normals[index]
            keep = found & usable(target - current, distance, sample_normals, normal)
            which, normals_, targets, row_weight = [np.flatnonzero(keep)], [normal[keep]], [target[keep]], \
                [np.ones(int(keep.sum()))]
            if len(input_index):   # reverse pairs: input sample -> nearest deformed model sample
                back_distance, back = cKDTree(current).query(input_samples, distance_upper_bound=limit,
                                                             workers=geometry.query_workers(len(input_samples)))
                ok = np.isfinite(back_distance)
                back = np.where(ok, back, 0)
                ok &= usable(input_samples - current[back], back_distance, input_sample_normals,
                             sample_normals[back])
                which.append(back[ok])
                normals_.append(sample_normals[back[ok]])
                targets.append(input_samples[ok])
                row_weight.append(np.full(int(ok.sum()), reverse_weight))
            which = np.concatenate(which)
            if len(which) < 10:
                break
            n_rows, q_rows = np.concatenate(normals_), np.concatenate(targets)
            wt = np.concatenate(row_weight)
            x_rows = samples[which]
            plane = _field_rows(w_index[which], w_value[which], n_rows, n_nodes)
            point = _field_rows(w_index[which], w_value[which], None, n_nodes)
            wt3 = np.repeat(wt, 3)
            # All weights 1 (reverse_weight 1, the default): the products without the diagonal
            # scalings, x * 1.0 being x and the sums taken in the same order (the same matrix)
            unit = bool((wt == 1.0).all())
            plane_t = plane.T if unit else plane.T @ scipy.sparse.diags(wt)
            point_t = point.T if unit else point.T @ scipy.sparse.diags(wt3)
            lhs = plane_t @ plane + point_weight * (point_t @ point) \
                + (stage * wt.sum() / n_nodes) * bending + regular
            rhs = plane.T @ (wt * np.einsum("ij,ij->i", n_rows, q_rows - x_rows)) \
                + point_weight * (point.T @ (wt3 * (q_rows - x_rows).ravel()))
            if anchor_lhs is not None:
                lhs, rhs = lhs + anchor_lhs, rhs + anchor_rhs
            # symmetric positive definite: minimum-degree ordering of A^T + A and diagonal pivots
            # (half of SuperLU's default COLAMD factorisation time here, same solution to 1e-13)
            translations = scipy.sparse.linalg.splu(
                lhs.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                options={"SymmetricMode": True}).solve(rhs).reshape(n_nodes, 3)
            moved = samples + np.einsum("pk,pkd->pd", w_value, translations[w_index])
            residual = np.einsum("ij,ij->i", normal, moved - target)
        stage_translations.append(translations)
    rms = float(np.sqrt(np.mean(residual[keep] ** 2))) if keep.any() else float("nan")
    return Deformation(nodes, translations, sigma, rms, float(keep.mean()), seam, node_sides, jaw_deg,
                       tuple(stage_translations))
