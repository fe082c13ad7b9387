"""Global initialisation of the model -> input alignment, independent of pose and framing.

The similarity ICP of :func:`facereg.landmarks.align.align_model` converges from a start within
~15-20 deg and ~15 mm of the answer. The starts here do not assume that the two faces look the
same way or that the input holds only a face:

1. **Nose-tip candidates** (:func:`nose_candidates`): the input is thinned to one point per 5 mm
   cell; at each point a plane is fitted to the points within `radius_mm` (35 mm) and the point's
   height above it along the plane normal (oriented like the surface normal) is its *protrusion*.
   Rotation and translation invariant, needs no colour. Points with too few near neighbours
   (spikes, stray triangles) are dropped; the top `count` protrusions, at least `separation_mm`
   apart, are the candidates (nose tip, chin, ears, shoulders, bumps of hair...).
2. **Rotation hypotheses**: for each candidate, the rotation taking the model's nose-tip plane
   normal (same definition on the model) onto the candidate's, rolled about it every `roll_step_deg`
   (20 deg), the model's nose tip on the candidate.
3. **Scoring**: every hypothesis moves a coarse sample of the model's face region (one point per
   12 mm) and scores the mean capped (10 mm) distance to the input's nearest vertices, counting a
   pair whose normals disagree as the cap (one kd-tree query for all). The best 8 hypotheses
   and the best roll of every candidate (a start 10 deg off in roll scores worse than a smooth
   scalp patch before the ICP, and wins after it) go to the coarse rigid ICP of
   :func:`facereg.landmarks.align.align_hypotheses`; distinct results are refined best first by
   its similarity ICP, and :func:`facereg.landmarks.match.match_landmarks` moves to the next one
   when the run is not a plausible face (:mod:`facereg.landmarks.plausibility`).

The facing-direction starts of :mod:`facereg.landmarks.align` (mean normal, most forward point)
are kept beside these and compete on the same score: on face-only scans they are as good. They
also come turned by +-25, +-45 and +-65 deg about the frame's up axis after each roll (24 more
starts, nose tip = the input's farthest point along the turned direction): on a profile-ish scan
(camera 45-70 deg to one side) the nose sits on the silhouette, where its one-sided neighbourhood
gives it a protrusion of 1-7 mm (ranks 90-2000 among the scan's points, 35 mm radius; 20 and 25
mm radii no better), so no nose-tip candidate is near it. Measured on the seven 40-70 deg pairs of
the widened benchmark that came out catastrophic and plausible (all with a profile scan): the
best start within 15 deg of the truth was missing in 4 of them before (their best 4 starts all
120-180 deg off: the face laid on the back of the head), and is the top-ranked start in all 4
with the turned starts (0-3 deg).

Measured (the same 12 model/input pairs each: ICT people, model = a face-only or a whole-head
instance, input = whole head and neck with 3 holes, no texture, yaw +-70, pitch +-35, roll +-35
deg, random translation; catastrophic = mean error > 15 mm; plus james -> the MeshMonk demo face,
real head-and-shoulders capture, 5 points):

========================================================  ============  =================
starts                                                    catastrophic  MeshMonk 5 points
========================================================  ============  =================
facing direction only (the previous default)              12 / 12       78 mm
nose candidates x 54 random SO(3) rotations each          4 / 12        3.2 mm
nose candidates x normal-aligned rolls every 20 deg       0 / 12        2.8-3.5 mm
========================================================  ============  =================

With these starts and the plausibility loop, a second sweep of 30 such pairs (seed 11): 0
catastrophic, 30 / 30 plausible, 3.88 mm mean error (worst pair 8.6 mm). On the project's own
face-only database (seed 1, 4 subjects, protocols II + III, 45 pairs) 0.84 % mismatch / 1.92 mm
against 0.79 % / 1.93 mm with the facing-direction starts alone. Two faults found on the way and
fixed: ranking raw starts put a start 10-20 deg off in roll below smooth scalp patches (fixed by
4 batched ICP steps on every start before ranking, :func:`batch_rigid_icp`, and by keeping the
best start of every candidate); a candidate's plane normal can differ from the model's by ~25 deg
(nose shapes), which the rolls plus ICP absorb.

The nose is the top candidate on james, the menpo template, the MeshMonk face and ICT heads
(35 mm radius; spikes and stray triangles dropped by the support test); aligning the two nose
planes leaves one free angle, so 18 rolls cover the rotation group where random rotations need
hundreds. Not measured: descriptor RANSAC (FPFH would have to be written with numpy or come
from open3d, a heavy dependency) and a 2-D landmark detector on renders (needs a model from a
registry and textured renders; geometry-only scans are a target). Cost: candidates ~0.1 s per
10-60k-vertex scan, scoring ~300 starts and ~20 coarse ICPs ~0.2-0.3 s.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from facereg import geometry
from facereg.mesh import FaceMesh

_NOSE_TIP = "nose_bridge_3"   # iBUG 30


def _thin(points: NDArray, spacing: float) -> NDArray[np.int64]:
    from facereg.landmarks.align import _thin as thin

    return thin(points, spacing)


def protrusion(points: ArrayLike, normals: ArrayLike, *, radius_mm: float = 35.0, min_support_mm: float = 10.0,
               min_support: int = 4) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Height of each point above the plane fitted to its neighbourhood, and that plane's normal.

    Parameters
    ----------
    points, normals : (p, 3) float
        A thinned sample of a surface (mm) and its unit normals (outward).
    radius_mm : float
        Neighbourhood radius of the plane fit.
    min_support_mm, min_support : float, int
        Points with fewer than `min_support` other points within `min_support_mm` get height
        -inf (spikes and stray triangles are not noses).

    Returns
    -------
    height : (p,) float
        (point - neighbourhood centroid) . plane normal, mm (-inf for unsupported points).
    plane_normal : (p, 3) float
        Unit plane normals, oriented like `normals`.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    tree = cKDTree(points)
    pairs = tree.query_pairs(radius_mm, output_type="ndarray")
    p = len(points)
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(p)])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(p)])
    adjacency = _canonical_ones(rows, cols, p)
    count = np.asarray(adjacency.sum(axis=1)).ravel()
    centroid = (adjacency @ points) / count[:, None]
    second = (adjacency @ (points[:, :, None] * points[:, None, :]).reshape(p, 9)).reshape(p, 3, 3)
    covariance = second / count[:, None, None] - centroid[:, :, None] * centroid[:, None, :]
    plane = np.linalg.eigh(covariance)[1][:, :, 0]
    plane *= np.where(np.einsum("ij,ij->i", plane, normals) < 0, -1.0, 1.0)[:, None]
    height = np.einsum("ij,ij->i", points - centroid, plane)
    near = tree.query_ball_point(points, min_support_mm, return_length=True) - 1
    height[(near < min_support) | (count < 3 * min_support)] = -np.inf
    return height, plane


def _canonical_ones(rows: NDArray, cols: NDArray, p: int) -> "scipy.sparse.csr_matrix":
    """(p, p) CSR of ones at the distinct (rows, cols): ``csr_matrix((ones, (rows, cols)))``, the
    same arrays (column indices sorted per row), by two stable 16-bit (radix) sorts instead of its
    per-row sorts (~2x cheaper on a scan's ~0.5 M pairs)."""
    if p >= 2 ** 16 or not len(rows):
        return scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(p, p))
    order = np.argsort(cols.astype(np.uint16), kind="stable")
    order = order[np.argsort(rows[order].astype(np.uint16), kind="stable")]
    indptr = np.zeros(p + 1, dtype=np.int64)
    np.cumsum(np.bincount(rows, minlength=p), out=indptr[1:])
    index_type = np.int32 if len(rows) < 2 ** 31 else np.int64
    return scipy.sparse.csr_matrix((np.ones(len(rows)), cols[order].astype(index_type), indptr.astype(index_type)),
                                   shape=(p, p))


def nose_candidates(mesh: FaceMesh, *, radius_mm: float = 35.0, spacing_mm: float = 5.0, count: int = 12,
                    separation_mm: float = 25.0, min_height_mm: float = 4.0
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The `count` most protruding points of `mesh`, at least `separation_mm` apart.

    Returns
    -------
    points : (c, 3) float, mm
    normals : (c, 3) float
        Their neighbourhood plane normals (see :func:`protrusion`).
    heights : (c,) float, mm
        Their protrusion, decreasing; only points above `min_height_mm` (c may be 0).
    """
    from facereg.landmarks.align import thin_vertices

    index = thin_vertices(mesh, spacing_mm)
    points = mesh.vertices[index]
    height, plane = protrusion(points, mesh.vertex_normals[index], radius_mm=radius_mm)
    order = np.argsort(-height)
    order = order[height[order] > min_height_mm]
    chosen: list[int] = []
    # squared distances decide all but the pairs within 1e-9 of the separation (those by the norm)
    low, high = (separation_mm * (1.0 - 1e-9)) ** 2, (separation_mm * (1.0 + 1e-9)) ** 2
    for i in order:   # greedy non-maximum suppression over a short sorted list
        if chosen:
            closest = float((((points[chosen] - points[i]) ** 2).sum(axis=1)).min())
            if closest < low or (closest <= high and not all(np.linalg.norm(points[i] - points[j]) >= separation_mm
                                                             for j in chosen)):
                continue
        chosen.append(int(i))
        if len(chosen) == count:
            break
    chosen_index = np.asarray(chosen, dtype=np.int64)
    return points[chosen_index], plane[chosen_index], height[chosen_index]


def model_nose(model_mesh: FaceMesh, names, positions: NDArray, region: NDArray, *, radius_mm: float = 35.0,
               spacing_mm: float = 5.0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The model's nose tip (its iBUG 30 landmark, or the most protruding point of its face region)
    and its plane normal by the same definition as the input candidates' (once per model, landmarks
    and parameters: :func:`facereg.landmarks.memo.memoised`)."""
    from facereg.landmarks.memo import memoised, points_key

    key = (f"nose:{radius_mm!r}:{spacing_mm!r}:{points_key(positions)}:{'|'.join(names)}:"
           f"{points_key(np.asarray(region, dtype=np.float64)[:, None])}")
    return memoised(model_mesh, key, lambda: _model_nose(model_mesh, names, positions, region,
                                                         radius_mm=radius_mm, spacing_mm=spacing_mm))


def _model_nose(model_mesh: FaceMesh, names, positions: NDArray, region: NDArray, *, radius_mm: float,
                spacing_mm: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    index = _thin(model_mesh.vertices, spacing_mm)
    points = model_mesh.vertices[index]
    names = tuple(names)
    if _NOSE_TIP in names:
        tip = np.asarray(positions[names.index(_NOSE_TIP)], dtype=np.float64)
    else:
        candidates = np.flatnonzero(region[index])
        height, _ = protrusion(points, model_mesh.vertex_normals[index], radius_mm=radius_mm)
        tip = points[candidates[int(np.argmax(height[candidates]))]]
    closest = model_mesh.closest_points(tip[None])
    normal_at_tip = model_mesh.face_normals[closest.face_index[0]]
    # Only the tip's plane is wanted: it depends on the points within radius_mm of the tip alone.
    near = np.linalg.norm(points - closest.points[0], axis=1) <= radius_mm + 1.0
    with_tip = np.vstack([points[near], closest.points])
    normals = np.vstack([model_mesh.vertex_normals[index[near]], normal_at_tip[None]])
    _, plane = protrusion(with_tip, normals, radius_mm=radius_mm, min_support=0)
    return closest.points[0], plane[-1]


def _rotation_between(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """Smallest rotation taking unit vector `a` to unit vector `b`."""
    axis = np.cross(a, b)
    sine, cosine = np.linalg.norm(axis), float(a @ b)
    if sine < 1e-9:
        if cosine > 0:
            return np.eye(3)
        other = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return Rotation.from_rotvec(np.pi * other / np.linalg.norm(other)).as_matrix()
    return Rotation.from_rotvec(axis / sine * np.arctan2(sine, cosine)).as_matrix()


class ScoringTarget:
    """The input thinned to one vertex per `spacing_mm` cell, with its normals and kd-tree: scoring
    hundreds of starts and the coarse rigid ICPs against it is ~4x cheaper than against a dense
    scan; they only have to rank the starts (the fine ICP uses the whole scan)."""

    def __init__(self, mesh: FaceMesh, *, spacing_mm: float = 3.0):
        from facereg.landmarks.align import thin_vertices

        index = thin_vertices(mesh, spacing_mm)
        self.points, self.normals = mesh.vertices[index], mesh.vertex_normals[index]
        self.tree = cKDTree(self.points)
        # the names the coarse ICP of facereg.landmarks.align pairs against (nearest vertices)
        self.vertices, self.vertex_normals, self.kdtree = self.points, self.normals, self.tree


def _turn(matrices: NDArray, vectors: NDArray) -> NDArray[np.float64]:
    """(h, s, 3) the vectors (s, 3) turned by the linear part of each of the matrices (h, 4, 4):
    one stacked matmul (~25x cheaper than the equivalent unoptimised einsum, equal to rounding)."""
    return vectors @ matrices[:, :3, :3].transpose(0, 2, 1)


def score_starts(samples: NDArray, sample_normals: NDArray, target: ScoringTarget, starts: NDArray, *,
                 cap_mm: float = 10.0, max_samples: int = 120) -> NDArray[np.float64]:
    """(h,) mean capped distance (mm) of the model samples (s, 3) moved by each start (h, 4, 4) to
    the nearest points of `target`; a pair whose normals disagree counts as `cap_mm`. At most
    `max_samples` samples are used (evenly strided)."""
    stride = max(1, int(np.ceil(len(samples) / max_samples)))
    samples, sample_normals = samples[::stride], sample_normals[::stride]
    moved = _turn(starts, samples) + starts[:, None, :3, 3]
    turned = _turn(starts, sample_normals)
    distance, index = target.tree.query(moved.reshape(-1, 3), distance_upper_bound=cap_mm,
                                         workers=geometry.query_workers(moved.size // 3))
    found = np.isfinite(distance)
    index = np.where(found, index, 0)
    agree = np.einsum("ij,ij->i", turned.reshape(-1, 3), target.normals[index]) > 0.3
    capped = np.where(found & agree, distance, cap_mm).reshape(len(starts), -1)
    return capped.mean(axis=1)


def batch_rigid_icp(samples: NDArray, sample_normals: NDArray, target: ScoringTarget, starts: NDArray, *,
                    iterations: int = 4, trim: float = 0.7, cap_mm: float = 20.0, max_samples: int = 120
                    ) -> NDArray[np.float64]:
    """(h, 4, 4) the starts after `iterations` trimmed point-to-plane rigid ICP steps, all at once.

    One kd-tree query per iteration for every start, then one batched 6 x 6 solve: the few steps
    that turn a start 10-20 deg off in roll into one the capped score ranks right, at ~1/20 of
    the cost of a separate ICP per start.
    """
    from facereg.landmarks.align import rigid_steps

    stride = max(1, int(np.ceil(len(samples) / max_samples)))
    samples, sample_normals = samples[::stride], sample_normals[::stride]
    matrices = np.array(starts, dtype=np.float64, copy=True)
    h, s = len(matrices), len(samples)
    for _ in range(iterations):
        moved = _turn(matrices, samples) + matrices[:, None, :3, 3]
        turned = _turn(matrices, sample_normals)
        distance, index = target.tree.query(moved.reshape(-1, 3), distance_upper_bound=cap_mm,
                                             workers=geometry.query_workers(moved.size // 3))
        found = np.isfinite(distance)
        index = np.where(found, index, 0)
        normal = target.normals[index].reshape(h, s, 3)
        closest = target.points[index].reshape(h, s, 3)
        distance = np.where(found, distance, np.inf).reshape(h, s)
        usable = found.reshape(h, s) & (np.einsum("hsi,hsi->hs", turned, normal) > 0.3)
        ranked = np.where(usable, distance, np.inf)
        count = usable.sum(axis=1)
        limit = np.take_along_axis(np.sort(ranked, axis=1),
                                   np.clip((trim * count).astype(np.int64), 0, s - 1)[:, None], axis=1)
        weight = (usable & (ranked <= limit)).astype(np.float64)
        centre = moved.mean(axis=1, keepdims=True)
        design = np.concatenate([np.cross(moved - centre, normal), normal], axis=2)        # (h, s, 6)
        rhs = -np.einsum("hsi,hsi->hs", moved - closest, normal)
        weighted = design * weight[:, :, None]
        lhs = weighted.transpose(0, 2, 1) @ design + 1e-6 * np.eye(6)
        solution = np.linalg.solve(lhs, (weighted.transpose(0, 2, 1) @ rhs[:, :, None]))[..., 0]
        solution[count < 10] = 0.0
        matrices = rigid_steps(solution, centre[:, 0]) @ matrices
    return matrices


def global_starts(model_mesh: FaceMesh, model_landmarks, input_mesh: FaceMesh, region: NDArray, *,
                  roll_step_deg: float = 20.0, count: int = 12, radius_mm: float = 35.0
                  ) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(h, 4, 4) rigid starts: model nose tip on each input nose-tip candidate, the two nose planes
    aligned, rolled about the candidate's plane normal every `roll_step_deg` (see the module
    docstring), and (h,) the candidate of each. Empty when the input has no protruding point."""
    positions = np.asarray(model_landmarks.positions, dtype=np.float64)
    tip, tip_normal = model_nose(model_mesh, model_landmarks.names, positions, region, radius_mm=radius_mm)
    points, normals, _ = nose_candidates(input_mesh, radius_mm=radius_mm, count=count)
    rolls = np.deg2rad(np.arange(0.0, 360.0, roll_step_deg))
    starts, group = [], []
    for which, (point, normal) in enumerate(zip(points, normals)):
        base = _rotation_between(tip_normal, normal)
        for roll in rolls:
            rotation = Rotation.from_rotvec(roll * normal).as_matrix() @ base
            matrix = np.eye(4)
            matrix[:3, :3] = rotation
            matrix[:3, 3] = point - rotation @ tip
            starts.append(matrix)
            group.append(which)
    return np.asarray(starts, dtype=np.float64).reshape(-1, 4, 4), np.asarray(group, dtype=np.int64)
