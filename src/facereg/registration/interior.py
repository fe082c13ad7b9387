"""Inner-mouth surface (a mouth bag) and eyeball proxies for registered faces.

Mouth bag. The ibug68 base leaves the mouth opening as a hole, so an open mouth (surprise, fear,
visemes, ``.fap`` playback) shows the background through the face. :func:`mouth_bag` builds a
closed pouch attached to the inner lip contour: rings of vertices that shrink towards a tip going
back into the head. Every bag vertex is a fixed linear combination of face vertices (the contour,
its centroid and the midpoint of ``jaw_03``/``jaw_13``, which lies behind the mouth), so the bag is
``weights @ face_vertices`` for any pose: it opens and closes with the lips of every morph target
and animation frame and needs no rig. The triangles continue the face's orientation across the
contour, so they face the viewer looking into the mouth (single-sided glTF materials show them).
The bag lives in the registration layer because it is a function of the shared topology only;
:mod:`facereg.export.interior` appends it to exported meshes (with a dark texel or colour).

Eyeball proxies. Scanners leave holes at the eyes (glossy cornea, lashes); the registration keeps
the closed eye triangles there on the smooth coarse surface (flag OUTSIDE), a flat patch. With
``eye_proxy`` :func:`eyeball_proxy` moves those OUTSIDE eye-region vertices along the face
normal onto the cap of a sphere (radius 12 mm or the contour's half width if larger) bulging in
front of the eye contour's plane by the sagitta of half the contour's half width, blended to the
vertex's own position over the outer 40 % towards the contour; a stand-in eyeball. Moving along the
normal only keeps the patch a height field, so nothing turns over; vertices on the scan are not moved.
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple

import numpy as np
import scipy.sparse
from numpy.typing import NDArray

from facereg import geometry

#: Bag rings: (scale of the contour about its centroid, depth as a fraction of the vector from the
#: contour's centroid to the midpoint of jaw_03/jaw_13); the last ring is the tip.
BAG_RINGS = ((0.92, 0.12), (0.75, 0.3), (0.5, 0.45), (0.0, 0.55))
EYEBALL_RADIUS_MM = 12.0


class InteriorMesh(NamedTuple):
    """Extra geometry attached to a registered face.

    weights : (k, n) scipy.sparse.csr_matrix
        New vertex positions as ``weights @ face_vertices``.
    faces : (f, 3) int64
        Triangles indexing ``[face vertices, new vertices]`` (new ones from n on).
    depth : (k,) float64
        Depth of each new vertex in the bag, 0 at the lips .. 1 at the tip (for shading).
    """

    weights: scipy.sparse.csr_matrix
    faces: NDArray[np.int64]
    depth: NDArray[np.float64]

    def vertices(self, face_vertices: NDArray) -> NDArray[np.float64]:
        """(k, 3) positions of the new vertices for face vertices (n, 3) (mm)."""
        return np.asarray(self.weights @ np.asarray(face_vertices, dtype=np.float64))


def _contour_loop(base, faces: NDArray) -> NDArray[np.int64] | None:
    """The mouth opening's border loop (through ``lip_inner_1``), in walking order."""
    names = list(base.point_names)
    if "lip_inner_1" not in names:
        return None
    start = names.index("lip_inner_1")
    neighbours = geometry.border_neighbours(faces)
    if len(neighbours.get(start, [])) != 2:
        return None
    loop, previous, current = [start], start, neighbours[start][0]
    while current != start:   # a loop of a few hundred border vertices
        loop.append(current)
        following = [v for v in neighbours[current] if v != previous]
        if len(following) != 1 or len(loop) > len(neighbours):
            return None
        previous, current = current, following[0]
    return np.array(loop, dtype=np.int64)


@lru_cache(maxsize=8)
def _bag_cached(faces_bytes: bytes, n: int, base) -> InteriorMesh | None:
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(-1, 3)
    loop = _contour_loop(base, faces)
    names = list(base.point_names)
    if loop is None or not all(name in names for name in ("jaw_03", "jaw_13")):
        return None
    # Orientation: the face holds the directed edge loop[0] -> loop[1] or its reverse.
    directed = {tuple(e) for e in faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2).tolist()}
    if (int(loop[0]), int(loop[1])) not in directed:
        loop = loop[::-1].copy()
    k = len(loop)
    centre = np.zeros(n)
    centre[loop] = 1.0 / k
    back = np.zeros(n)
    back[names.index("jaw_03")] += 0.5
    back[names.index("jaw_13")] += 0.5
    back -= centre                                   # a vector: weights sum to 0
    contour = scipy.sparse.csr_matrix((np.ones(k), (np.arange(k), loop)), shape=(k, n))
    rows, depth = [], []
    for scale, fraction in BAG_RINGS:
        ring = scale * contour + scipy.sparse.csr_matrix(np.tile((1.0 - scale) * centre + fraction * back, (k, 1)))
        if scale == 0.0:
            ring = ring[:1]
        rows.append(ring)
        depth.extend([fraction / BAG_RINGS[-1][1]] * ring.shape[0])
    weights = scipy.sparse.vstack(rows).tocsr()
    weights.eliminate_zeros()
    triangles = []
    previous = loop
    start = n
    for scale, _ in BAG_RINGS:
        if scale == 0.0:
            tip = start
            triangles.append(np.stack([np.roll(previous, -1), previous, np.full(k, tip)], axis=1))
            break
        ring = np.arange(start, start + k)
        a0, a1, b0, b1 = previous, np.roll(previous, -1), ring, np.roll(ring, -1)
        triangles.append(np.stack([a1, a0, b0], axis=1))
        triangles.append(np.stack([a1, b0, b1], axis=1))
        previous, start = ring, start + k
    bag_faces = np.vstack(triangles).astype(np.int64)
    result = InteriorMesh(weights, bag_faces, np.array(depth))
    result.faces.flags.writeable = False
    return result


def mouth_bag(base, faces: NDArray, vertex_count: int) -> InteriorMesh | None:
    """The mouth bag of a registered topology (see the module notes).

    Parameters
    ----------
    base : BaseModel
        The base model (needs ``lip_inner_*`` and ``jaw_03``/``jaw_13``; else None).
    faces : (m, 3) int
        The fine triangles.
    vertex_count : int
        Number of face vertices n.
    """
    return _bag_cached(np.ascontiguousarray(faces, dtype=np.int64).tobytes(), int(vertex_count), base)


def eyeball_proxy(vertices: NDArray, status: NDArray, base, topology, *, outside_flag=np.uint8(4),
                  radius_mm: float = EYEBALL_RADIUS_MM) -> NDArray[np.float64]:
    """Vertices with the OUTSIDE vertices of each eye region moved onto a proxy eyeball.

    Parameters
    ----------
    vertices : (n, 3) float
        Registered vertices (mm); the first base points include ``eye_<side>_0..5``.
    status : (n,) uint8
        Registration flags; only vertices with `outside_flag` move.
    base : BaseModel
    topology : Topology
    radius_mm : float
        Smallest sphere radius (an adult eyeball is about 12 mm).

    Returns
    -------
    (n, 3) float64, a new array.
    """
    vertices = np.array(vertices, dtype=np.float64)
    names = list(base.point_names)
    regions = np.array(base.regions)
    b = base.point_count
    base_normals = geometry.vertex_normals(vertices[:b], np.asarray(base.triangles))
    for side in ("right", "left"):
        contour_names = [f"eye_{side}_{i}" for i in range(6)]
        if not all(name in names for name in contour_names) or f"eye_{side}" not in regions:
            continue
        contour = [names.index(name) for name in contour_names]
        in_region = regions[topology.vertex_parent_face] == f"eye_{side}"
        move = in_region & ((status & outside_flag) > 0)
        move[:b] = False
        if not move.any():
            continue
        points = vertices[contour]
        centre = points.mean(axis=0)
        normal = geometry.normalize_rows(base_normals[contour].sum(axis=0)[None])[0]
        half_width = float(np.linalg.norm(points - centre, axis=1).max())
        radius = max(radius_mm, half_width)
        # The cap of the eyeball sphere in front of the contour plane, as a height over that plane:
        # moving only along the normal keeps the patch a height field (nothing turns over).
        offset = vertices[move] - centre
        height = offset @ normal
        rho = np.linalg.norm(offset - height[:, None] * normal, axis=1)
        bulge = radius - np.sqrt(radius ** 2 - min(half_width, radius) ** 2 * 0.25)
        cap = np.sqrt(np.maximum(radius ** 2 - rho ** 2, 0.0)) - (radius - bulge)
        blend = np.clip((half_width - rho) / (0.4 * half_width), 0.0, 1.0)   # 0 at the contour
        vertices[move] += (blend * (np.maximum(cap, 0.0) - height))[:, None] * normal
    return vertices


def _fill_energy(faces: NDArray, n: int) -> scipy.sparse.csr_matrix:
    """(n, n) ``L.T @ L`` of the uniform Laplacian :func:`fill_unseen` minimises (a vertex on the
    mesh border takes its border neighbours only). Made once per topology (every scan registered
    with one base and level count shares it); not to be modified."""
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    return _fill_energy_of(faces.tobytes(), int(n))


@lru_cache(maxsize=4)
def _fill_energy_of(faces_bytes: bytes, n: int) -> scipy.sparse.csr_matrix:
    faces = np.frombuffer(faces_bytes, dtype=np.int64).reshape(-1, 3)
    adjacency = geometry.vertex_adjacency(faces, n)
    border_edges = geometry.boundary_edges(faces)
    if len(border_edges):
        # border vertices: the Laplacian along the border (see fill_unseen)
        on_border = np.zeros(n, dtype=bool)
        on_border[border_edges.ravel()] = True
        along = geometry.vertex_adjacency(faces, n, edges=border_edges)
        adjacency = (scipy.sparse.diags((~on_border).astype(np.float64)) @ adjacency
                     + scipy.sparse.diags(on_border.astype(np.float64)) @ along)
    laplacian = geometry.uniform_laplacian(adjacency.tocsr())
    return (laplacian.T @ laplacian).tocsr()


def fill_unseen(vertices: NDArray, faces: NDArray, free: NDArray, *, reference: NDArray | None = None,
                rounds: int = 6) -> NDArray[np.float64]:
    """Vertices with the `free` ones moved onto the smoothest surface through all the others.

    Where the scan has no surface (a hole, a side it did not see), the subdivision leaves each new
    vertex at the midpoint of its parents: the coarse triangles, faceted along their edges, with a
    step where they meet the scan. Minimising the uniform bi-Laplacian energy with the other
    vertices held gives a surface that joins the scan with matching tangents and passes through the
    held base points. A vertex on the mesh's border (a forehead above a cropped scan's top) is
    smoothed along the border only: the umbrella over its one-sided ring pulled the border into the
    mesh between the held base points (scallops of up to 2 mm on the registered template's forehead
    edge). A fill that would turn a triangle over (against `reference`, or against its
    neighbourhood: a local flip) that was not turned before keeps the midpoints of that triangle and
    one ring around it, and the rest is solved again, so the fill never adds a fold-over. Measured
    in ``register`` (issue 15, 65 scans of the 210 database with automatic landmarks): normal jumps
    378 -> 210 per scan, fold-overs 20.0 -> 18.3, local flips 10.4 -> 9.2, the vertices on the scan
    unchanged; over a 12 mm hole cut in james's cheek the filled vertices lie 0.31 mm from the
    removed surface (1.11 before). Solved by libigl's ``min_quad_with_fixed`` (its sparse Cholesky;
    equal to scipy's ``splu`` to 1e-10 mm): importing scipy.sparse.linalg would add 0.15 s to
    ``register``.

    Parameters
    ----------
    vertices : (n, 3) float
        Registered vertices (mm).
    faces : (m, 3) int
        The registration's triangles.
    free : (n,) bool
        Vertices to place (the scan does not reach them). A region of them that touches no held
        vertex stays near where it is (a tiny pull to the current positions keeps the system regular).
    reference : (m, 3) float, optional
        Per-triangle fold reference (the base triangle's normal, see
        :func:`facereg.registration.quality.fold_reference_normals`); without it nothing is guarded.
    rounds : int
        Most solves; if the last still turns a triangle, nothing is filled.

    Returns
    -------
    (n, 3) float64, a new array.
    """
    from facereg._imports import import_igl

    igl = import_igl()   # its sparse Cholesky: scipy.sparse.linalg would cost 0.15 s of import per command

    start = np.array(vertices, dtype=np.float64)
    free = np.array(free, dtype=bool)
    if not free.any():
        return start
    faces = np.asarray(faces)
    n = len(start)
    # |L x|^2 + 1e-9 |x - start|^2 (the tiny pull keeps a region touching no held vertex regular)
    energy = (_fill_energy(faces, n) + 1e-9 * scipy.sparse.identity(n)).tocsc()
    pull = -1e-9 * start
    folded_before = None
    if reference is not None:
        from facereg.registration.quality import local_flip_mask

        folded_before = np.einsum("ij,ij->i", geometry.face_normals_unnormalized(start, faces), reference) < 0
        flipped_before = local_flip_mask(start, faces)
    vertices = start
    for _ in range(rounds):
        if not free.any():
            return start
        known = np.flatnonzero(~free)
        vertices = igl.min_quad_with_fixed(energy, pull, known, start[known], pd=True)
        if reference is None:
            break
        turned = ((np.einsum("ij,ij->i", geometry.face_normals_unnormalized(vertices, faces), reference) < 0) & ~folded_before
                  | local_flip_mask(vertices, faces) & ~flipped_before)
        if not turned.any():
            return vertices
        # keep the midpoints of the faces the fill would turn over, and one ring around them
        keep = np.zeros(n, dtype=bool)
        keep[faces[turned].ravel()] = True
        keep[faces[geometry.corner_any(keep, faces)].ravel()] = True
        free &= ~keep
    return vertices if reference is None else start   # still turning something: no fill


#: Fractions of the way from the flat base-surface position back to where it is tried for an unseen
#: vertex of a fold-over by :func:`unfold_unseen` (largest first: the smallest move that opens it).
UNFOLD_FRACTIONS = (0.75, 0.5, 0.25, 0.0)


def unfold_unseen(vertices: NDArray, faces: NDArray, free: NDArray, *, reference: NDArray, flat: NDArray,
                  fractions: tuple[float, ...] = UNFOLD_FRACTIONS, rings: int = 4, sweeps: int = 4
                  ) -> NDArray[np.float64]:
    """Vertices with the `free` vertices of fold-overs moved toward the flat base surface until they open.

    What is left folded after the repair and the fill lies mostly off the scan (issue 15, 79 scans
    of the 210 database with more than 5 fold-overs: half the folded triangles have no corner on the
    scan): on a profile scan the automatic landmarks of the far side are guesses tens of mm off, the
    base triangles between them stand at odd angles, and the smooth surface through the seen side
    and those points turns against them. A vertex off the scan has no position to keep, and at its
    flat position (its subdivision parameter in its base triangle, ``flat``) every fine triangle
    with all its corners there faces its base triangle's way (its fold reference, unless the base
    triangle stands). So the free vertices of folded triangles (against `reference` or locally), grown
    by 0..`rings` rings over free vertices, are moved to ``flat + f (x - flat)`` for each fraction f
    of `fractions`; each connected patch keeps the move when it leaves fewer folded plus locally
    flipped triangles within a ring of it and no more folded ones (and so does the whole mesh).
    Repeated while it helps (`sweeps`). Vertices on the scan never move; fold-overs never grow.
    Measured on the 210 database (bench/batch210.py, automatic landmarks): fold-overs per scan
    13.1 -> 10.6 (profile 38.3 -> 28.6, max 361 -> 272), landmark error, coverage and the vertices
    on the scan unchanged; about 0.2 s CPU on a scan where a folded or locally flipped triangle
    touches an off-scan vertex, nothing otherwise.

    Parameters
    ----------
    vertices : (n, 3) float
        Registered vertices (mm).
    faces : (m, 3) int
    free : (n,) bool
        Vertices that may move (off the scan, not base points, not held by the lip seam or an eyeball).
    reference : (m, 3) float
        Per-triangle fold reference (:func:`facereg.registration.quality.fold_reference_normals`).
    flat : (n, 3) float
        Each vertex's position on the flat base triangulation (mm).

    Returns
    -------
    (n, 3) float64, a new array.
    """
    vertices = np.array(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    free = np.asarray(free, dtype=bool)
    flat = np.asarray(flat, dtype=np.float64)
    n = len(vertices)
    incidence = geometry.vertex_face_incidence(faces, n)

    from facereg.registration.quality import _row_entries

    def bad(x):
        fine = geometry.face_normals_unnormalized(x, faces)
        vertex_sum = incidence @ fine
        neighbourhood = geometry.corner_sum(vertex_sum, faces) - 2.0 * fine
        return ((np.einsum("ij,ij->i", fine, reference) < 0), (np.einsum("ij,ij->i", fine, neighbourhood) < 0),
                fine, vertex_sum)

    def bad_after_move(x, moved):
        # bad(x) when only the vertices `moved` differ from the current state: the triangles around
        # them and their neighbours' fans are redone (bincount adds each CSR row's terms in order, as
        # the sparse product does: the same bits as the whole-mesh masks)
        changed = geometry.corner_any(moved, faces)
        corner = np.zeros(n, dtype=bool)
        corner[faces[changed].ravel()] = True
        affected = geometry.corner_any(corner, faces)
        trial_fine = fine.copy()
        trial_fine[changed] = geometry.face_normals_unnormalized(x, faces[changed])
        rows = np.flatnonzero(corner)
        at, count = _row_entries(incidence.indptr, rows)
        row = np.repeat(np.arange(len(rows)), count)
        terms = incidence.data[at, None] * trial_fine[incidence.indices[at]]
        sums = vertex_sum.copy()
        for axis in range(3):
            sums[rows, axis] = np.bincount(row, weights=terms[:, axis], minlength=len(rows))
        trial_fold, trial_local = fold.copy(), local.copy()
        trial_fold[changed] = np.einsum("ij,ij->i", trial_fine[changed], reference[changed]) < 0
        own = trial_fine[affected]
        trial_local[affected] = np.einsum("ij,ij->i", own, geometry.corner_sum(sums, faces[affected]) - 2.0 * own) < 0
        return trial_fold, trial_local

    fold, local, fine, vertex_sum = bad(vertices)
    if not free[faces[fold | local]].any():
        return vertices
    adjacency = geometry.vertex_adjacency(faces, n).tocsr()
    for _ in range(sweeps):
        progress = False
        for ring in range(rings + 1):
            for fraction in fractions:
                region = np.zeros(n, dtype=bool)
                region[faces[fold | local].ravel()] = True
                region &= free
                for _ in range(ring):
                    region |= (adjacency @ region.astype(np.float64)) > 0
                    region &= free
                index = np.flatnonzero(region)
                if not len(index):
                    continue
                label, count, vertex_label = geometry.vertex_set_patches(adjacency, index, n)
                face_label = _faces_near_patches(vertex_label, faces)
                trial = vertices.copy()
                trial[index] = flat[index] + fraction * (vertices[index] - flat[index])
                trial_fold, trial_local = bad_after_move(trial, region)
                touched = face_label >= 0

                def per_patch(mask):
                    return np.bincount(face_label[touched & mask], minlength=count)

                before_fold, after_fold = per_patch(fold), per_patch(trial_fold)
                before_local, after_local = per_patch(local), per_patch(trial_local)
                better = (after_fold <= before_fold) & (after_fold + after_local < before_fold + before_local)
                take = index[better[label]]
                if not len(take):
                    continue
                candidate = vertices.copy()
                candidate[take] = trial[take]
                taken = np.zeros(n, dtype=bool)
                taken[take] = True
                new_fold, new_local = bad_after_move(candidate, taken)
                if new_fold.sum() <= fold.sum() and new_fold.sum() + new_local.sum() < fold.sum() + local.sum():
                    vertices = candidate
                    fold, local, fine, vertex_sum = bad(vertices)
                    progress = True
        if not progress or not free[faces[fold | local]].any():
            break
    return vertices


def _faces_near_patches(vertex_label: NDArray, faces: NDArray, ids: NDArray | None = None) -> NDArray:
    """The patch of each face (of `ids`, default all) within one ring of a patch of `vertex_label`
    (n,) (:func:`facereg.geometry.vertex_set_patches`), -1 elsewhere: a local flip depends on
    the fans around a triangle, so a patch's move is judged on those faces too."""
    near = np.full(len(vertex_label), -1)
    patch_face = geometry.corner_max(vertex_label, faces)
    on_patch = np.flatnonzero(patch_face >= 0)
    np.maximum.at(near, faces[on_patch].ravel(), np.repeat(patch_face[on_patch], 3))
    return geometry.corner_max(near, faces if ids is None else faces[ids])


#: :func:`untangle_unseen`: projected area (along a triangle's fold reference and along its
#: neighbourhood normal) below which a triangle is pushed open, as a fraction of the median triangle area.
UNTANGLE_TARGET = 0.05
#: Weight of the opening term against the smoothness of the fill (both in mm^2, areas over the
#: median edge length).
UNTANGLE_WEIGHT = 200.0


#: :func:`untangle_on_scan`: largest distance (fraction of the median edge length) a vertex may be
#: put back onto the scan after a step in its scan triangle's plane; a step jumping farther is halved.
ON_SCAN_JUMP = 0.5


def untangle_unseen(vertices: NDArray, faces: NDArray, free: NDArray, *, reference: NDArray,
                    iterations: int = 30, rings: int = 3, target: float = UNTANGLE_TARGET,
                    weight: float = UNTANGLE_WEIGHT, damping: float = 1.0) -> NDArray[np.float64]:
    """Vertices with the `free` vertices around fold-overs moved so that the triangles open.

    What :func:`fill_unseen` and :func:`unfold_unseen` leave folded lies mostly off the scan (issue
    15, the 48 profile scans of the 210 database with automatic landmarks: 596 of 772 folded
    triangles have a corner off the scan, 357 all three): beside the unseen mouth corner (its lip
    triangles standing on edge), in the unseen eye (the eyeball proxy's vertices) and along thin
    base triangles between guessed landmarks of the far brow and eye, where the smooth fill crosses
    its neighbours. Moving them toward the flat base surface does not open most of them: there the
    flat surface lies far from the fill and the seen side beside it. Those vertices have no
    position to keep, so they are solved for: the fill's energy (the uniform bi-Laplacian,
    :func:`fill_unseen`) plus a penalty on every triangle whose area projected along its fold
    `reference`, or along the normal of its neighbourhood (a local flip), is below `target` x the
    median triangle area, minimised by Gauss-Newton steps (the projected area is linear in each
    corner) over the free vertices within `rings` rings of a folded or locally flipped triangle
    (and within 2 x `rings` of those found at the start), each step halved until the energy goes
    down. A connected patch of moved vertices is kept only if it leaves fewer folded plus locally
    flipped triangles around it and no more folded ones, so fold-overs never grow. Vertices on the
    scan, base points and other held vertices never move. Only the triangles around the movable
    vertices are recomputed per step. Measured on the 210 database (bench/batch210.py, automatic
    landmarks): fold-overs per scan mean / median / max, profile 16.1 / 10 / 75 -> 5.8 / 5.5 / 18,
    face 3.6 / 2 / 36 -> 2.3 / 2 / 22, all 6.7 / 4 / 75 -> 3.4 / 3 / 22, no scan more; local flips
    (50 scans) 612 -> 371, normal jumps 13,055 -> 12,830; landmark error and the vertices on the scan
    unchanged (one scan's mouth corner is now laid, see :func:`facereg.registration.subdivide.register`);
    the mesh-quality bench (21 scans + james) unchanged. Also tried: a target of 0.2 (more creases:
    normal jumps 13,361) or 0.02 (360 fold-overs left on 50 scans, 304 now), a patch guard that
    also counts normal jumps (326; with no more jumps allowed at all 648).

    Parameters
    ----------
    vertices : (n, 3) float
        Registered vertices (mm).
    faces : (m, 3) int
    free : (n,) bool
        Vertices that may move (off the scan, not base points, not held by the lip seam; the
        registration lets the eyeball proxy's move too).
    reference : (m, 3) float
        Per-triangle fold reference (:func:`facereg.registration.quality.fold_reference_normals`).
    iterations : int
        Most Gauss-Newton steps.
    rings : int
        Free vertices within this many rings of a bad triangle move.
    target, weight, damping : float
        Opening area (fraction of the median triangle area), weight of the opening term, and the
        step damping (mm^-2 x mm^2: a Levenberg-Marquardt term on the step).

    Returns
    -------
    (n, 3) float64, a new array.
    """
    return _open_folds(vertices, faces, free, reference=reference, iterations=iterations, rings=rings,
                       target=target, weight=weight, damping=damping)[0]


def untangle_on_scan(mesh, vertices: NDArray, faces: NDArray, free: NDArray, *, reference: NDArray,
                     on_scan: NDArray, scan_face: NDArray, scan_barycentric: NDArray, iterations: int = 30,
                     rings: int = 3, target: float = UNTANGLE_TARGET, weight: float = UNTANGLE_WEIGHT,
                     damping: float = 1.0) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """Vertices around fold-overs on the scan moved along the scan until the triangles open.

    The on-scan stage of the fold-over repair in ``register`` (before :func:`release_folds_off_scan`). What the repair
    (:func:`facereg.registration.quality.untangle`) and the off-scan stages leave folded lies partly
    on the scan (issue 15, the 210 database with automatic landmarks: on profile scans 196 of 304
    folded triangles, on the far side of the nose bridge, under the nose, at the mouth corners and
    in the thin base triangle ``chin, chin_right, jaw_07``): pleats where projecting along the
    normals put neighbouring vertices in the wrong order on the scan. It is the solve of
    :func:`untangle_unseen` (the fill energy plus a penalty on triangles whose area projected along
    their fold reference or their neighbourhood normal is below `target`, Gauss-Newton, a connected
    patch kept only if it leaves fewer folded plus locally flipped triangles around it and no more
    folded ones) with the `on_scan` vertices stepping in the plane of their scan triangle and put
    back onto the scan by closest point after every step (a step is halved while one of them would
    land farther than :data:`ON_SCAN_JUMP` x the median edge length from where it stepped to), so
    they end on the scan; the other free vertices move freely as in :func:`untangle_unseen`. Nothing
    runs unless a folded triangle touches a free vertex. Base points (landmarks) are never free;
    the registration frees mesh-border vertices too (the mouth corners fold there). Measured on the
    210 database (bench/batch210.py, automatic landmarks, with the chin-point fix of
    :func:`facereg.registration.subdivide._frontal_projection`): fold-overs per scan mean / median /
    max 3.7 / 3 / 35 -> 0.7 / 0 / 7, profile 5.9 / 5 / 16 -> 1.7 / 1 / 7, scans over 5: 39 -> 4, none
    got more; landmark error unchanged; on-scan vertices moved at most 2.7 mm (profile scans); 0.11 s
    CPU per profile scan where it runs. Also tried: a pull of each on-scan vertex to where it was
    (opened fewer), capping every step at half an edge (stalls: with the neighbourhood normals held,
    the Gauss-Newton direction need not descend), the mesh border held (168 fold-overs left, 147 now).

    Parameters
    ----------
    mesh : FaceMesh
        The scan (mm).
    vertices : (n, 3) float
        Registered vertices (mm).
    faces : (m, 3) int
    free : (n,) bool
        Vertices that may move (not base points, not held by the lip seam).
    reference : (m, 3) float
        Per-triangle fold reference (:func:`facereg.registration.quality.fold_reference_normals`).
    on_scan : (n,) bool
        Free vertices that lie on the scan: they move along it; the other free ones move freely.
    scan_face, scan_barycentric : (n,) int, (n, 3) float
        The scan triangle and barycentric coordinates of each vertex.
    iterations, rings, target, weight, damping
        As :func:`untangle_unseen`.

    Returns
    -------
    vertices, scan_face, scan_barycentric : new arrays, the last two updated for the on-scan
    vertices that moved.
    """
    faces = np.asarray(faces, dtype=np.int64)
    free = np.asarray(free, dtype=bool)
    if not (_folded(vertices, faces, reference) & geometry.corner_any(free, faces)).any():   # none it could open
        return np.array(vertices, dtype=np.float64), np.array(scan_face), np.array(scan_barycentric)
    return _open_folds(vertices, faces, free, reference=reference, iterations=iterations, rings=rings,
                       target=target, weight=weight, damping=damping,
                       surface=(mesh, np.asarray(on_scan, bool) & np.asarray(free, bool), scan_face,
                                scan_barycentric))


def _folded(vertices: NDArray, faces: NDArray, reference: NDArray) -> NDArray[np.bool_]:
    """(m,) triangles whose normal points against their fold `reference` (m, 3)."""
    return np.einsum("ij,ij->i", geometry.face_normals_unnormalized(vertices, faces), reference) < 0


def release_folds_off_scan(mesh, vertices: NDArray, faces: NDArray, free: NDArray, *, reference: NDArray,
                           status: NDArray, scan_face: NDArray, scan_barycentric: NDArray, outside_flag: int,
                           iterations: int = 30, rings: int = 1, target: float = UNTANGLE_TARGET,
                           weight: float = UNTANGLE_WEIGHT, damping: float = 1.0
                           ) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64], NDArray[np.uint8]]:
    """Fold-overs still there after every on-scan stage, opened by letting their vertices leave the scan.

    The last stage of the fold-over repair in ``register``. What :func:`untangle_on_scan` leaves
    folded are pleats the scan's own surface cannot open: in the crease between the nose bridge and
    an inner eye corner, at a lip corner, beside a brow point, where an automatic landmark put a
    base point a millimetre or two from where the surface would let its fan lie flat. The solve of
    :func:`untangle_unseen` is run with every `free` vertex within `rings` of such a fold movable
    (on the scan or not); each moved vertex then goes back to its closest scan point unless that
    turns a triangle over (folded or locally flipped) that the solve had opened; the ones that stay
    off the scan are flagged `outside_flag` with their closest scan triangle (as every OUTSIDE
    vertex). The solve's own patch guard keeps a patch only if it leaves fewer bad triangles around
    it and no more folded ones, and the put-back never leaves more folded triangles than the solve.

    Only free vertices within ``2 * rings + 1`` rings of a fold-over take part: the local flips
    elsewhere (a crease of the scan itself) stay on the scan.

    Measured on the 210 database with automatic landmarks (bench/batch210.py, session 11):
    fold-overs per scan mean / max 0.7 / 7 -> 0.1 / 3, scans over 5: 4 -> 0, landmark error and
    wall time unchanged, coverage 0.8141 -> 0.8139; it moved vertices on 60 of the 204 scans, 7.4
    per scan on average (max 82), of which 3.1 (max 36) stay off the scan, at most 0.75 mm from it
    (95th percentile of the per-scan largest 0.51 mm). Tried: 3 rings (on the four worst scans 7, 6,
    5, 3 -> 2, 2, 2, 0 instead of 3, 3, 2, 0 with 9-36 off the scan, but 53-98 off, up to 4 mm); every free
    vertex near a fold *or a local flip* (it then ran on 193 scans and took vertices up to 6.7 mm
    off); the uniform membrane of :func:`facereg.registration.quality._release_folds` over the whole
    patch (more folds: the membrane of a curved crease turns over).

    Parameters
    ----------
    mesh, vertices, faces, free, reference
        As :func:`untangle_on_scan`.
    status, scan_face, scan_barycentric : (n,) uint8, (n,) int, (n, 3) float
        The registration's flags and where each vertex lies on the scan.
    outside_flag : int
        The flag of a vertex off the scan (low three bits of `status` replaced).
    iterations, rings, target, weight, damping
        As :func:`untangle_unseen`.

    Returns
    -------
    vertices, scan_face, scan_barycentric, status : new arrays.
    """
    from facereg.registration.quality import _flip_mask

    vertices = np.array(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    free = np.asarray(free, dtype=bool)
    scan_face, scan_barycentric = np.array(scan_face, dtype=np.int64), np.array(scan_barycentric, dtype=np.float64)
    status = np.array(status, dtype=np.uint8)

    fold = _folded(vertices, faces, reference) & geometry.corner_any(free, faces)
    if not fold.any():
        return vertices, scan_face, scan_barycentric, status
    # only around the fold-overs: a local flip elsewhere (a crease of the scan itself) stays on the scan
    near = np.zeros(len(vertices), dtype=bool)
    near[faces[fold].ravel()] = True
    near = geometry.grow_rings(near, geometry.vertex_adjacency(faces, len(vertices)).tocsr(), 2 * rings + 1)
    opened = _open_folds(vertices, faces, free & near, reference=reference, iterations=iterations, rings=rings,
                         target=target, weight=weight, damping=damping)[0]
    moved = np.flatnonzero(np.any(opened != vertices, axis=1))
    if not len(moved):
        return vertices, scan_face, scan_barycentric, status
    closest = mesh.closest_points(opened[moved])
    result = opened.copy()
    result[moved] = closest.points
    incidence = geometry.vertex_face_incidence(faces, len(vertices))
    bad_opened = _flip_mask(opened, faces, reference, incidence)
    trying = np.zeros(len(vertices), dtype=bool)
    trying[moved] = True
    for _ in range(8):   # undo the put-back around triangles it turned over
        undo = np.zeros(len(vertices), dtype=bool)
        undo[faces[_flip_mask(result, faces, reference, incidence) & ~bad_opened].ravel()] = True
        undo &= trying
        if not undo.any():
            break
        result[undo] = opened[undo]
        trying &= ~undo
    if _folded(result, faces, reference).sum() > _folded(opened, faces, reference).sum():
        result, trying[:] = opened, False
    off = moved[~trying[moved]]
    scan_face[moved], scan_barycentric[moved] = closest.face_index, closest.barycentric
    status[off] = (status[off] & ~np.uint8(7)) | np.uint8(outside_flag)
    return result, scan_face, scan_barycentric, status


def _open_folds(vertices: NDArray, faces: NDArray, free: NDArray, *, reference: NDArray, iterations: int,
                rings: int, target: float, weight: float, damping: float, surface=None):
    """The solve of :func:`untangle_unseen` and :func:`untangle_on_scan`: (positions, scan face,
    scan barycentric), the last two None without `surface` (``(mesh, on_surface, face, bary)``:
    the `on_surface` vertices step in their scan triangle's plane and go back onto `mesh` by
    closest point after every step, a step halved while one would jump farther than
    :data:`ON_SCAN_JUMP` x the median edge length; `face`, `bary` are their scan triangle and
    barycentric coordinates, updated for those that move)."""
    from facereg._imports import import_igl

    igl = import_igl()
    start = np.array(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    free = np.asarray(free, dtype=bool)
    n = len(start)
    incidence = geometry.vertex_face_incidence(faces, n)
    unit_reference = geometry.normalize_rows(np.asarray(reference, dtype=np.float64))

    def flags(fine, vertex_sum, ids):
        """Folded and locally flipped marks of faces `ids`, and their areas projected along the
        reference and along the neighbourhood normal with those unit normals."""
        own = fine[ids]
        neighbourhood = geometry.corner_sum(vertex_sum, faces[ids]) - 2.0 * own
        unit_neighbourhood = geometry.normalize_rows(neighbourhood)
        folded = np.einsum("ij,ij->i", own, unit_reference[ids]) < 0
        flipped = np.einsum("ij,ij->i", own, neighbourhood) < 0
        return folded, flipped, ((0.5 * np.einsum("ij,ij->i", own, unit_reference[ids]), unit_reference[ids]),
                                 (0.5 * np.einsum("ij,ij->i", own, unit_neighbourhood), unit_neighbourhood))

    fine = geometry.face_normals_unnormalized(start, faces)   # length 2 x area
    vertex_sum = incidence @ fine
    everything = np.arange(len(faces))
    folded, flipped, _ = flags(fine, vertex_sum, everything)
    seeds = (folded | flipped) & geometry.corner_any(free, faces)
    original = (None, None) if surface is None else surface[2:]
    if not seeds.any():
        return start, *original
    adjacency = geometry.vertex_adjacency(faces, n).tocsr()

    def faces_touching(mask):
        return np.flatnonzero(geometry.corner_any(mask, faces))

    # The vertices that may move: free ones within `rings` of the bad triangles found now. Only the
    # triangles around them (`window`) and their neighbours' fans change; the work is done there.
    seed_vertices = np.zeros(n, dtype=bool)
    seed_vertices[faces[seeds].ravel()] = True
    movable = geometry.grow_rings(seed_vertices, adjacency, 2 * rings) & free
    window = faces_touching(geometry.grow_rings(movable, adjacency, 1))   # normals or fans change
    window_corners = np.zeros(n, dtype=bool)
    window_corners[faces[window].ravel()] = True
    around = faces_touching(window_corners)              # their normals enter the fans
    corner_ids = np.flatnonzero(window_corners)
    corner_incidence = incidence[corner_ids]
    energy = _fill_energy(faces, n)
    area = 0.5 * np.linalg.norm(fine, axis=1)
    edges = geometry.unique_edges(faces)
    scale = float(np.median(np.linalg.norm(start[edges[:, 0]] - start[edges[:, 1]], axis=1))) + 1e-12
    goal = target * float(np.median(area))
    strength = weight / scale ** 2

    def evaluate(x):
        """Flags and projected areas of the window's faces at positions x (only movable vertices differ)."""
        trial_fine = fine.copy()
        trial_fine[around] = geometry.face_normals_unnormalized(x, faces[around])
        sums = vertex_sum.copy()
        sums[corner_ids] = corner_incidence @ trial_fine
        return flags(trial_fine, sums, window), trial_fine, sums

    def merit(x, projected):
        shortfall = sum(float((np.minimum(a - goal, 0.0) ** 2).sum()) for a, _ in projected)
        d = x[moving_ids] - start[moving_ids]
        # |L x|^2 / 2 relative to the start, from the rows of the movable vertices only
        smooth = float(np.einsum("ij,ij->", d, energy_rows @ start)) + 0.5 * float(np.einsum("ij,ij->", d, energy_block @ d))
        return smooth + 0.5 * strength * shortfall

    if surface is not None:
        mesh, on_surface, scan_face, scan_bary = surface
        on_surface = np.asarray(on_surface, dtype=bool)
        scan_face, scan_bary = np.array(scan_face, dtype=np.int64), np.array(scan_bary, dtype=np.float64)
        jump = ON_SCAN_JUMP * scale
    moving_ids = np.flatnonzero(movable)
    energy_rows = energy[moving_ids]
    energy_block = energy_rows[:, moving_ids]
    x = start.copy()
    (window_folded, window_flipped, projected), _, _ = evaluate(x)
    current = merit(x, projected)
    position = np.full(n, -1)
    position[moving_ids] = np.arange(len(moving_ids))
    for _ in range(iterations):
        bad = (window_folded | window_flipped) & free[faces[window]].any(axis=1)
        if not bad.any():
            break
        region = np.zeros(n, dtype=bool)
        region[faces[window[bad]].ravel()] = True
        region = geometry.grow_rings(region, adjacency, rings) & movable
        index = np.flatnonzero(region)
        column = np.full(n, -1)
        column[index] = np.arange(len(index))
        rows, columns, values, rhs = [], [], [], []
        count = 0
        for along, normal in projected:
            active = np.flatnonzero((along < goal) & region[faces[window]].any(axis=1))
            corners = x[faces[window[active]]]
            for k in range(3):
                # d(area along normal) / d(corner k) = normal x (next-next corner - next corner) / 2
                gradient = 0.5 * np.cross(normal[active], corners[:, (k + 2) % 3] - corners[:, (k + 1) % 3])
                at = column[faces[window[active], k]]
                moving = at >= 0
                row = count + np.flatnonzero(moving)
                for axis in range(3):
                    rows.append(row)
                    columns.append(3 * at[moving] + axis)
                    values.append(gradient[moving, axis])
            rhs.append(goal - along[active])
            count += len(active)
        m = len(index)
        jacobian = scipy.sparse.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(columns))),
                                           shape=(count, 3 * m))
        block = energy_block[position[index]][:, position[index]]
        smooth = scipy.sparse.kron(block, scipy.sparse.identity(3), format="csr")
        gradient_smooth = energy_rows[position[index]] @ x
        linear = gradient_smooth.reshape(-1) - strength * (jacobian.T @ np.concatenate(rhs))
        if surface is None:
            system = (smooth + strength * (jacobian.T @ jacobian) + damping * scipy.sparse.identity(3 * m)).tocsc()
        else:   # on-scan vertices step in their scan triangle's plane: x = x0 + basis @ u
            basis = _step_basis(mesh, scan_face[index], on_surface[index])
            system = (basis.T @ (smooth + strength * (jacobian.T @ jacobian)) @ basis
                      + damping * scipy.sparse.identity(basis.shape[1])).tocsc()
            linear = basis.T @ linear
        step = igl.min_quad_with_fixed(system, linear[:, None], np.zeros(0, dtype=np.int64), np.zeros((0, 1)),
                                       pd=True)[:, 0]
        step = (step if surface is None else basis @ step).reshape(-1, 3)
        if surface is not None:
            on_step = on_surface[index]
            on_index = index[on_step]
        fraction = 1.0
        for _ in range(8):   # halve the step until the energy goes down
            trial = x.copy()
            trial[index] += fraction * step
            if surface is not None and len(on_index):   # back onto the scan
                closest = mesh.closest_points(trial[on_index])
                if closest.distance_mm.max() > jump:
                    fraction *= 0.5
                    continue
                trial[on_index] = closest.points
            trial_flags = evaluate(trial)[0]
            value = merit(trial, trial_flags[2])
            if value < current:
                break
            fraction *= 0.5
        else:
            break
        x, current = trial, value
        window_folded, window_flipped, projected = trial_flags
        if surface is not None and len(on_index):
            scan_face[on_index], scan_bary[on_index] = closest.face_index, closest.barycentric
    # keep each connected patch of moved vertices only where it leaves fewer bad triangles around it
    moved = np.flatnonzero(np.any(x != start, axis=1))
    if not len(moved):
        return start, *original
    label, patches, vertex_label = geometry.vertex_set_patches(adjacency, moved, n)
    face_label = _faces_near_patches(vertex_label, faces, window)
    touched = face_label >= 0
    folded_before, flipped_before = folded[window], flipped[window]

    def per_patch(mask):
        return np.bincount(face_label[touched & mask], minlength=patches)

    fold_before, fold_after = per_patch(folded_before), per_patch(window_folded)
    bad_before = fold_before + per_patch(flipped_before)
    bad_after = fold_after + per_patch(window_flipped)
    keep = (fold_after <= fold_before) & (bad_after < bad_before)
    result = start.copy()
    taken = moved[keep[label]]
    result[taken] = x[taken]
    (result_folded, _, _), _, _ = evaluate(result)
    if result_folded.sum() > folded_before.sum():
        return start, *original
    if surface is None:
        return result, None, None
    kept_face, kept_bary = np.array(original[0]), np.array(original[1])
    kept_face[taken], kept_bary[taken] = scan_face[taken], scan_bary[taken]
    return result, kept_face, kept_bary


def _step_basis(mesh, scan_face: NDArray, on_surface: NDArray) -> scipy.sparse.csr_matrix:
    """(3k, j) the step basis of :func:`_open_folds` for k vertices: two unit tangents of its scan
    triangle for a vertex `on_surface`, the three axes for the others."""
    k = len(scan_face)
    normal = geometry.face_normals(mesh.vertices, mesh.faces[scan_face[on_surface]])
    helper = np.where(np.abs(normal[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    first = geometry.normalize_rows(np.cross(normal, helper))
    second = np.cross(normal, first)
    width = np.where(on_surface, 2, 3)
    column_start = np.cumsum(width) - width
    rows, columns, values = [], [], []
    on, off = np.flatnonzero(on_surface), np.flatnonzero(~on_surface)
    for axis in range(3):
        rows += [3 * on + axis, 3 * on + axis, 3 * off + axis]
        columns += [column_start[on], column_start[on] + 1, column_start[off] + axis]
        values += [first[:, axis], second[:, axis], np.ones(len(off))]
    return scipy.sparse.csr_matrix((np.concatenate(values), (np.concatenate(rows), np.concatenate(columns))),
                                   shape=(3 * k, int(width.sum())))



# ----- attaching the bag to a mesh to export or render ------------------------------------------------
#: sRGB of the bag near the lips and at its back.
MOUTH_LIGHT = (118, 42, 46)
MOUTH_DARK = (46, 14, 18)
_TEXELS = ((0.004, 0.004), (0.012, 0.004))   # (u, v) in the layout's empty bottom-left margin


def _topology_for(base_name: str, vertex_count: int, faces):
    from facereg.registration import load_base
    from facereg.registration.subdivide import MAX_LEVELS, subdivide

    base = load_base(base_name)
    for levels in range(MAX_LEVELS + 1):
        topology = subdivide(base, levels)
        if topology.vertex_count > vertex_count:
            return None
        if topology.vertex_count == vertex_count and np.array_equal(topology.faces, faces):
            return base, topology
    return None


def with_interior(arguments: dict, base_name: str | None) -> dict:
    """GLB arguments (see :func:`facereg.export.gltf.write_glb`) with the mouth bag appended.

    Parameters
    ----------
    arguments : dict
        ``vertices`` (n, 3) mm, ``faces`` (m, 3), optional ``morph_targets``, ``uv``/``face_uv``/
        ``texture`` or ``vertex_colors``.
    base_name : str or None
        The registration's base ('base_ibug68', ...); None returns `arguments` unchanged.

    Returns
    -------
    dict, a new one (inputs are not modified).
    """
    if base_name is None:
        return arguments
    vertices = np.asarray(arguments["vertices"], dtype=np.float64)
    faces = np.asarray(arguments["faces"], dtype=np.int64)
    try:
        found = _topology_for(base_name, len(vertices), faces)
    except Exception:   # not a shipped base: nothing to attach to
        return arguments
    if found is None:
        return arguments
    base, topology = found
    bag = mouth_bag(base, topology.faces, topology.vertex_count)
    if bag is None:
        return arguments
    n = len(vertices)
    result = dict(arguments)
    result["vertices"] = np.vstack([vertices, bag.vertices(vertices)])
    result["faces"] = np.vstack([faces, bag.faces])
    if arguments.get("morph_targets"):
        result["morph_targets"] = {name: np.vstack([np.asarray(d, dtype=np.float64),
                                                    bag.vertices(np.asarray(d, dtype=np.float64))])
                                   for name, d in arguments["morph_targets"].items()}
    deep = bag.depth >= 0.5
    texture = arguments.get("texture")
    if texture is not None and arguments.get("uv") is not None:
        texture = np.array(texture, dtype=np.uint8, copy=True)
        h, w = texture.shape[:2]
        for (u, v), colour in zip(_TEXELS, (MOUTH_LIGHT, MOUTH_DARK)):
            col, row = int(u * w), int((1.0 - v) * h)
            texture[max(row - 2, 0):row + 3, max(col - 2, 0):col + 3] = colour
        uv = np.asarray(arguments["uv"], dtype=np.float64)
        face_uv = arguments.get("face_uv")
        face_uv = faces if face_uv is None else np.asarray(face_uv, dtype=np.int64)
        u0 = len(uv)
        uv = np.vstack([uv, np.array(_TEXELS)])
        corner_vertex = bag.faces
        is_new = corner_vertex >= n
        depth = np.where(is_new, bag.depth[np.maximum(corner_vertex - n, 0)], 0.0)
        bag_uv = np.where(depth >= 0.5, u0 + 1, u0)
        result.update(uv=uv, face_uv=np.vstack([face_uv, bag_uv]), texture=texture)
    elif arguments.get("vertex_colors") is not None:
        colours = np.where(deep[:, None], MOUTH_DARK, MOUTH_LIGHT).astype(np.uint8)
        result["vertex_colors"] = np.vstack([np.asarray(arguments["vertex_colors"], dtype=np.uint8), colours])
    else:
        colours = np.full((n, 3), (205, 190, 180), dtype=np.uint8)
        result["vertex_colors"] = np.vstack([colours, np.where(deep[:, None], MOUTH_DARK, MOUTH_LIGHT)
                                             .astype(np.uint8)])
    return result


#: Shipped bases a registered face may be in (the mouth bag is attached to their inner lip contour).
_BASES = ("base_ibug68", "base_facereg48")


def frames_with_interior(frames: NDArray, faces: NDArray, options: dict, *,
                         base_names: tuple[str, ...] = _BASES) -> tuple[NDArray, NDArray, dict]:
    """Frames of a registered face, with the render options of :func:`facereg.render.render_mesh`
    (``uv``/``face_uv``/``texture`` or none), and the mouth bag appended as the GLB exports have it
    (:func:`with_interior`), so renders of open mouths are not see-through.

    Parameters
    ----------
    frames : (f, n, 3) float
        Vertex positions (mm) of each frame in a shipped base's topology.
    faces : (m, 3) int
    options : dict
        Render options; a new dict is returned.
    base_names : tuple of str
        The bases the face may be in (default every shipped one).

    Returns
    -------
    frames (f, n + k, 3), faces (m + j, 3), options -- or the inputs unchanged for another mesh.
    """

    frames = np.asarray(frames, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    arguments = dict(vertices=frames[0], faces=faces,
                     morph_targets={str(k): frames[k] - frames[0] for k in range(1, len(frames))})
    if options.get("texture") is not None:
        arguments.update(uv=options["uv"], face_uv=options.get("face_uv"), texture=options["texture"])
    for base_name in base_names:
        result = with_interior(arguments, base_name)
        if result is not arguments:
            break
    else:
        return frames, faces, options
    first = result["vertices"]
    frames = np.stack([first] + [first + result["morph_targets"][str(k)] for k in range(1, len(frames))])
    options = dict(options)
    if "texture" in options:
        options.update(uv=result["uv"], face_uv=result["face_uv"], texture=result["texture"])
    else:
        options["vertex_colors"] = result["vertex_colors"]
    return frames, result["faces"], options
