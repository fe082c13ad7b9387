"""An ARKit-ready blendshape rig for any registered neutral: ICT-FaceKit's shapes by deformation transfer.

The paper transfers expressions of artificial models onto scanned faces (section IV). Here the
artificial model is ICT-FaceKit, whose 53 expression shapes are named after Apple ARKit's:

1. ICT's generic neutral (skin + eyeballs, what a scanner sees) is registered into the shared
   topology with its own 68 landmark vertices, like any scan (:func:`ict_registration`).
2. Every ICT shape is evaluated at the same surface points (each registered vertex keeps its ICT
   triangle and barycentric coordinates), giving ICT's shapes in the shared topology
   (:func:`ict_shapes`, cached in ``cache_dir()/rig/``: computed once per model, base and level).
3. Each shape is carried onto the target's registered neutral by deformation transfer (Sumner &
   Popovic 2004, in the Poisson form of :class:`GradientTransfer`, same result as
   :class:`~facereg.animation.transfer.DeformationTransfer`): the per-triangle deformation
   gradients of ICT neutral -> shape, rotated into the target's frame, solved in least squares on
   the target (one factorisation for all shapes; the eye openings' triangles weigh little,
   ``opening_weight``, so the lids follow their skin). Where ICT's shape does not move the result fades
   to zero (``locality_mm``), and the lid gap of every eye-opening or -closing shape is made to
   follow ICT's (``close_lids``).

Eye openings. The base triangles inside each eye contour (region ``eye_right``/``eye_left``) lie on
the eyeball in a scan, but a blinking lid must cover them. In ICT's shapes that change the lid gap
(blink, squint, wide, look up/down) the vertices inside the contour of each eye whose gap changes take
their place in a registration of the shape itself (on the closing lid, as in a scan of that expression);
elsewhere (the other eye of a one-sided shape, the other shapes) their displacements are filled
harmonically from the contour, so the opening moves with the lids.

Names. ``names="arkit"`` (default) gives ARKit's 52 names in Apple's order
(:data:`facereg.animation.arkit.ARKIT_NAMES`): ICT's split ``browInnerUp_L/_R`` and
``cheekPuff_L/_R`` are summed, ``tongueOut`` is absent (ICT has no tongue shape; :attr:`Rig.notes`
says so). ``names="ict"`` keeps ICT's 53 config names.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.animation.arkit import ARKIT_ABSENT_IN_ICT, ARKIT_FROM_ICT, ARKIT_NAMES
from facereg.animation.reliability import HarmonicFill, vertex_weights
from facereg.animation.transfer import anchor_components, neutral_similarity, triangle_frames
from facereg.errors import DatasetError, InputFileError
from facereg.io.atomic import atomic_write_bytes
from facereg.mesh import FaceMesh
from facereg.paths import cache_dir
from facereg.registration import subdivide
from facereg.registration.base import load_base

NAME_SETS = ("arkit", "ict")
_RIG_CACHE_FORMAT = 18  # bump when the registration or evaluation that builds the cache changes
#: Relative lid-gap change above which a shape counts as opening or closing the eyes.
_LID_CHANGE = 0.15
#: Default weight of the eye openings' triangles in the deformation-transfer solve (build_rig).
OPENING_WEIGHT = 0.01
#: Eye contour base points (iBUG 37/41, 38/40 right eye; 43/47, 44/46 left): upper and lower lid.
LID_PAIRS = {"right": (("eye_right_1", "eye_right_5"), ("eye_right_2", "eye_right_4")),
             "left": (("eye_left_1", "eye_left_5"), ("eye_left_2", "eye_left_4"))}
_SHIPPED_BASES = ("ibug68", "facereg48")


# ----- ICT in the shared topology ----------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class IctShapes:
    """ICT-FaceKit's neutral and expression shapes in a registered topology (mm, ICT's frame).

    Attributes
    ----------
    neutral : (n, 3) float64
        ICT's generic neutral registered with its own landmarks.
    faces : (m, 3) int64
        The shared topology.
    names : tuple of str
        ICT's 53 config expression names.
    displacements : (53, n, 3) float32
        Each shape minus the neutral at the same surface points, eye openings filled (module notes).
    status : (n,) uint8
        Registration flags of the neutral.
    base_name : str
    levels : int
    """

    neutral: NDArray[np.float64]
    faces: NDArray[np.int64]
    names: tuple[str, ...]
    displacements: NDArray[np.float32]
    status: NDArray[np.uint8]
    base_name: str
    levels: int

    def displacement(self, name: str) -> NDArray[np.float64]:
        return np.asarray(self.displacements[self.names.index(name)], dtype=np.float64)


def ict_landmarks(model, vertices: ArrayLike | None = None):
    """The iBUG-68 landmarks of an ICT instance (its landmark vertices; default the neutral)."""
    from facereg.io.landmarks import Landmarks

    points = model.neutral if vertices is None else np.asarray(vertices, dtype=np.float64)
    return Landmarks.from_scheme("ibug68", points[model.landmark_vertices()])


def ict_registration(model, *, base: str = "ibug68", levels: int = 4, vertices: ArrayLike | None = None):
    """Register an ICT instance (default the neutral; skin + eyeballs) with its own landmarks.

    Returns the :class:`~facereg.registration.Registration` and the (n,) ICT triangle (row of
    ``model.faces``) under each registered vertex.
    """
    from facereg.registration import register

    positions = model.neutral if vertices is None else np.asarray(vertices, dtype=np.float64)
    mask = model.part_face_mask("scan")
    mesh = FaceMesh(vertices=positions, faces=model.faces[mask], name="ICT-FaceKit")
    # The lip seam stays open: a closed seam puts each upper/lower inner-lip pair on one ICT surface
    # point, and every shape would then move both lips alike (a mouth that cannot open).
    registration = register(mesh, ict_landmarks(model, positions), base=base, levels=levels, close_seam=False)
    return registration, np.flatnonzero(mask)[registration.scan_face]


def eye_opening_vertices(base_name: str, levels: int, *, side: str | None = None) -> NDArray[np.bool_]:
    """(n,) True for the vertices strictly inside the eye contours (every incident triangle in an eye
    region); only those of the ``"right"`` or ``"left"`` eye with `side`."""
    base = load_base(base_name)
    topology = subdivide(base, levels)
    regions = ("eye_right", "eye_left") if side is None else (f"eye_{side}",)
    in_eye = base.region_mask(*regions)[topology.face_parent]
    n = topology.vertex_count
    touches_other = np.zeros(n, dtype=bool)
    touches_other[topology.faces[~in_eye].ravel()] = True
    inside = np.zeros(n, dtype=bool)
    inside[topology.faces[in_eye].ravel()] = True
    return inside & ~touches_other


def _ict_fingerprint(source: Path) -> str:
    stat = source.stat()
    text = f"{source.resolve()}|{stat.st_size}|{stat.st_mtime_ns}"
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def ict_shapes(*, base: str = "ibug68", levels: int = 4, source: Path | str | None = None, cache: bool = True,
               cache_root: Path | str | None = None) -> IctShapes:
    """ICT's 53 expression shapes in the topology of `base` subdivided `levels` times (cached).

    Parameters
    ----------
    base : str
        A shipped base model name (ibug68, facereg48).
    levels : int
        Subdivision levels.
    source : path, optional
        The ICT-FaceKit model (default :func:`facereg.models.ict.default_ict_source`).
    cache : bool
        Read and write ``<cache_root>/rig/ict-<key>-<base>-L<levels>.npz`` (about 10 MB at level 4),
        the key hashing the model file's path, size and time.
    cache_root : path, optional
        Default ``cache_dir()``.

    Raises
    ------
    InputFileError
        The ICT model is missing or unreadable.
    """
    from facereg.models.ict import default_ict_source, load_ict

    path = Path(source).expanduser() if source is not None else default_ict_source()
    if not path.exists():
        load_ict(path)   # raises the loader's one-line message
    base_name = str(base).removeprefix("base_")
    file = (Path(cache_root) if cache_root is not None else cache_dir()) / "rig" / \
        f"ict-{_ict_fingerprint(path)}-{base_name}-L{int(levels)}-v{_RIG_CACHE_FORMAT}.npz"
    if cache and file.is_file():
        try:
            with np.load(file, allow_pickle=False) as data:
                return IctShapes(data["neutral"], data["faces"], tuple(str(n) for n in data["names"]),
                                 data["displacements"], data["status"], base_name, int(levels))
        except (OSError, ValueError, KeyError):
            pass   # damaged: rebuild
    model = load_ict(path)
    registration, triangle = ict_registration(model, base=base_name, levels=levels)
    names = model.config_expression_names
    rows = [model.expression_index(n) for n in names]
    corners = model.faces[triangle]                                        # (n, 3) ICT vertices
    bary = registration.scan_barycentric
    deltas = np.asarray(model.expression_deltas[rows], dtype=np.float64)  # (53, 26719, 3)
    displacements = np.einsum("nk,enkd->end", bary, deltas[:, corners])
    inside = eye_opening_vertices(base_name, levels)
    filler = HarmonicFill(registration.faces, registration.vertex_count)
    flat = displacements.transpose(1, 0, 2).reshape(registration.vertex_count, -1)
    displacements = filler.fill(flat, ~inside).reshape(registration.vertex_count, len(names), 3).transpose(1, 0, 2)
    # Shapes that open or close the lids: the eye opening follows the lid surface, found as a scan's
    # is, by registering the shape itself (its landmarks move with it) and keeping its opening.
    # Only the eye whose gap changes: the shape's registration also places the other eye's opening a
    # little elsewhere (0.6-1.4 mm with eyeSquint_R / eyeBlink_R), which would open that eye.
    rest = lid_gaps(registration.vertices, base_name)
    opening = {side: eye_opening_vertices(base_name, levels, side=side) for side in rest}
    for j, row in enumerate(rows):
        gaps = lid_gaps(registration.vertices + displacements[j], base_name)
        changed = [side for side in rest if abs(gaps[side] / rest[side] - 1.0) > _LID_CHANGE]
        if changed:
            moved = np.asarray(model.expression_deltas[row], dtype=np.float64)
            shape_registration, _ = ict_registration(model, base=base_name, levels=levels,
                                                     vertices=model.neutral + moved)
            for side in changed:
                own = opening[side]
                displacements[j, own] = shape_registration.vertices[own] - registration.vertices[own]
    shapes = IctShapes(np.array(registration.vertices), np.array(registration.faces), tuple(names),
                       displacements.astype(np.float32), np.array(registration.status), base_name, int(levels))
    if cache:
        import io

        buffer = io.BytesIO()
        np.savez(buffer, neutral=shapes.neutral, faces=shapes.faces, names=np.array(shapes.names),
                 displacements=shapes.displacements, status=shapes.status)
        try:
            file.parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(file, buffer.getvalue())
        except OSError:   # a read-only cache only costs time next run
            pass
    return shapes


# ----- the rig -------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Rig:
    """A registered neutral with named blendshapes (one displacement field per name), mm.

    Attributes
    ----------
    neutral : (n, 3) float64
    faces : (m, 3) int64
    names : list of str
        Morph target names (ARKit's or ICT's).
    displacements : (k, n, 3) float64
        Shape minus neutral for weight 1.
    uv, face_uv, texture : optional
        The neutral's texture mapping and image, kept as given.
    base_name : str
    levels : int
    notes : list of str
        What the caller should know (absent names, ...).
    seconds : float
        Time the transfer took.
    """

    neutral: NDArray[np.float64]
    faces: NDArray[np.int64]
    names: list[str]
    displacements: NDArray[np.float64]
    uv: NDArray[np.float64] | None = None
    face_uv: NDArray[np.int64] | None = None
    texture: NDArray[np.uint8] | None = None
    base_name: str = "ibug68"
    levels: int = 4
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def displacement(self, name: str) -> NDArray[np.float64]:
        return self.displacements[self.names.index(name)]

    def pose(self, weights: Mapping[str, float] | ArrayLike) -> NDArray[np.float64]:
        """(n, 3) the neutral plus the weighted shapes (a mapping name -> weight or a (k,) vector)."""
        if isinstance(weights, Mapping):
            unknown = [n for n in weights if n not in self.names]
            if unknown:
                raise ValueError(f"unknown shape {unknown[0]!r}; the rig has {self.names}")
            vector = np.array([float(weights.get(n, 0.0)) for n in self.names])
        else:
            vector = np.asarray(weights, dtype=np.float64).ravel()
        return self.neutral + np.tensordot(vector, self.displacements, axes=1)

    def mesh(self, name: str | None = None) -> FaceMesh:
        """The neutral (or shape `name` at weight 1) as a FaceMesh with the neutral's texture."""
        vertices = self.neutral if name is None else self.neutral + self.displacement(name)
        return FaceMesh(vertices, self.faces, uv=self.uv, face_uv=self.face_uv, texture=self.texture,
                        name=name or "neutral")

    def glb_arguments(self) -> dict:
        """Keyword arguments for ``facereg.export.gltf.write_glb(path, **...)`` (no animation)."""
        arguments = dict(vertices=self.neutral, faces=self.faces, name="face",
                         morph_targets=dict(zip(self.names, self.displacements)))
        if self.uv is not None and self.face_uv is not None:
            arguments.update(uv=self.uv, face_uv=self.face_uv, texture=self.texture)
        return arguments


def match_topology(faces: ArrayLike, *, path: Path | str | None = None) -> tuple[str, int]:
    """(base name, levels) of a registered mesh from its faces (the shipped bases, levels 0..7).

    Raises
    ------
    DatasetError
        The faces are not those of a shipped base subdivided: not a facereg registration.
    """
    from facereg.registration.subdivide import MAX_LEVELS

    faces = np.asarray(faces, dtype=np.int64)
    for base_name in _SHIPPED_BASES:
        count = len(load_base(base_name).triangles)
        for levels in range(MAX_LEVELS + 1):
            if count * 4 ** levels == len(faces):
                topology = subdivide(base_name, levels)
                if np.array_equal(topology.faces, faces):
                    return base_name, levels
    raise DatasetError(f"{len(faces)} triangles in no shipped registered topology; give a neutral registered "
                       "with facereg register (base ibug68 or facereg48)", path=path)


def lid_gaps(vertices: ArrayLike, base_name: str) -> dict[str, float]:
    """Mean upper-to-lower lid distance (mm) per eye, from the eye contour base points."""
    base = load_base(base_name)
    vertices = np.asarray(vertices, dtype=np.float64)
    index = {name: i for i, name in enumerate(base.point_names)}
    return {side: float(np.mean([np.linalg.norm(vertices[index[a]] - vertices[index[b]]) for a, b in pairs]))
            for side, pairs in LID_PAIRS.items()}


def _gradients(rest: NDArray, deformed: NDArray, faces: NDArray) -> NDArray[np.float64]:
    """(k, m, 3, 3) Sumner-Popovic gradients ``S = V~ V^-1``, the rest frames inverted once for all shapes
    (:func:`~facereg.animation.transfer.deformation_gradients` solves per shape; same result)."""
    rest_frames, rest_valid = triangle_frames(rest, faces)
    inverse = np.linalg.inv(np.where(rest_valid[:, None, None], rest_frames, np.eye(3)))
    out = np.empty((len(deformed), len(faces), 3, 3))
    for k, vertices in enumerate(deformed):
        frames, valid = triangle_frames(vertices, faces)
        np.matmul(frames, inverse, out=out[k])
        out[k][~(valid & rest_valid)] = np.eye(3)
    return out


class GradientTransfer:
    """Deformation transfer as a Poisson problem in the vertices alone (Botsch et al. 2006).

    Minimises ``sum_j area_j |grad_j(x) - S_j P_j|_F^2`` over the target's vertices x, where
    ``grad_j(x)`` is the gradient of the piecewise-linear map on target triangle j, ``S_j`` the
    source's deformation gradient and ``P_j`` the projector onto the triangle's plane. The normal
    equations are the cotangent Laplacian of the target (n unknowns instead of Sumner & Popovic's
    n + m with a fourth vertex per triangle), factorised once. The optimal fourth vertex satisfies
    the normal part exactly, so the result equals :class:`~facereg.animation.transfer.DeformationTransfer`'s
    (measured: identical to 1e-9 mm on james); with the triangular solves below it is several times
    faster for 51 shapes. Translation per component as there: pinned, then shifted
    onto the anchor's mean. `face_weights` (m,) multiply the triangles' areas in the energy.
    """

    def __init__(self, target_neutral: ArrayLike, faces: ArrayLike, *, face_weights: ArrayLike | None = None):
        import scipy.sparse
        import scipy.sparse.linalg

        from facereg.geometry import connected_component_labels

        self.neutral = np.asarray(target_neutral, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        n = len(self.neutral)
        corners = self.neutral[self.faces]
        e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
        normal = np.cross(e1, e2)
        double_area = np.linalg.norm(normal, axis=1)
        valid = double_area > max(float(np.median(double_area)), 1e-300) * 1e-9
        self.valid_faces = np.flatnonzero(valid)
        faces_v, corners = self.faces[valid], corners[valid]
        unit = normal[valid] / double_area[valid, None]
        # grad phi_c = n x (edge opposite c) / (2 area), counter-clockwise
        opposite = np.stack([corners[:, 2] - corners[:, 1], corners[:, 0] - corners[:, 2],
                             corners[:, 1] - corners[:, 0]], axis=1)               # (m, 3 corners, 3)
        grads = np.cross(unit[:, None, :], opposite) / double_area[valid, None, None]
        self._projector = np.eye(3) - unit[:, :, None] * unit[:, None, :]          # (m, 3, 3)
        root_area = np.sqrt(0.5 * double_area[valid])
        if face_weights is not None:
            root_area = root_area * np.sqrt(np.asarray(face_weights, dtype=np.float64)[valid])
        m = len(faces_v)
        rows = np.broadcast_to((3 * np.arange(m))[:, None, None] + np.arange(3)[None, :, None], (m, 3, 3))
        cols = np.broadcast_to(faces_v[:, None, :], (m, 3, 3))
        data = np.transpose(grads, (0, 2, 1)) * root_area[:, None, None]           # [j, axis l, corner c]
        matrix = scipy.sparse.csr_matrix((data.ravel(), (rows.ravel(), cols.ravel())), shape=(3 * m, n))
        used = np.zeros(n, dtype=bool)
        used[faces_v] = True
        labels = connected_component_labels(faces_v, n)
        _, first = np.unique(np.where(used, labels, -1), return_index=True)
        pinned = first[used[first]]
        free_mask = used.copy()
        free_mask[pinned] = False
        self._free = np.flatnonzero(free_mask)
        self._root_area, self._labels, self._used = root_area, labels, used
        self._matrix_free = matrix[:, self._free].tocsc()
        normal_matrix = (self._matrix_free.T @ self._matrix_free).tocsc()
        factor = scipy.sparse.linalg.splu(normal_matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                                          options=dict(SymmetricMode=True))
        # SuperLU's own solve takes many right-hand sides one by one (5-10x slower here than two
        # sparse triangular solves on all 153 columns at once): keep the factors, A = Pr^T L U Pc^T.
        self._lower, self._upper = factor.L.tocsr(), factor.U.tocsr()
        self._perm_r, self._perm_c = factor.perm_r, factor.perm_c

    def _solve_normal(self, rhs: NDArray) -> NDArray[np.float64]:
        import scipy.sparse.linalg

        permuted = np.empty_like(rhs)
        permuted[self._perm_r] = rhs
        lower = scipy.sparse.linalg.spsolve_triangular(self._lower, permuted, lower=True, unit_diagonal=True)
        return scipy.sparse.linalg.spsolve_triangular(self._upper, lower, lower=False)[self._perm_c]

    def solve(self, gradients: ArrayLike, anchor_displacements: ArrayLike, *,
              mask: ArrayLike | None = None) -> NDArray[np.float64]:
        """(k, n, 3) displacements (mm) following the gradients (k, m, 3, 3); as ``DeformationTransfer.solve``."""
        n = len(self.neutral)
        gradients = np.asarray(gradients, dtype=np.float64).reshape(-1, len(self.faces), 3, 3)
        anchor = np.asarray(anchor_displacements, dtype=np.float64).reshape(-1, n, 3)
        k = len(gradients)
        target = gradients[:, self.valid_faces] @ self._projector                 # (k, m, d, l)
        rhs = (np.transpose(target, (1, 3, 0, 2)) * self._root_area[:, None, None, None]).reshape(-1, 3 * k)
        positions = np.zeros((n, 3 * k))
        # the pinned vertices sit at 0; the rest follows up to that translation
        positions[self._free] = self._solve_normal(np.asarray(self._matrix_free.T @ rhs))
        displacement = positions.reshape(n, k, 3).transpose(1, 0, 2) - self.neutral[None]
        weights = np.ones(n) if mask is None else np.asarray(mask, dtype=np.float64)
        return anchor_components(displacement, anchor, self._labels, self._used, weights)


def lid_contours(base_name: str, levels: int) -> dict[str, tuple[NDArray[np.int64], NDArray[np.int64]]]:
    """Per eye, the (upper, lower) lid-margin vertices paired by position from the outer to the inner
    corner (the corners themselves excluded): vertices on the base edges 0-1-2-3 and 0-5-4-3 of the
    eye contour ``eye_<side>_0..5`` at equal subdivision parameters."""
    base = load_base(base_name)
    topology = subdivide(base, levels)
    index = {name: i for i, name in enumerate(base.point_names)}
    corners = base.triangles[topology.vertex_parent_face]                 # (n, 3) base points
    bary = topology.vertex_barycentric
    out = {}
    for side in ("right", "left"):
        c = [index[f"eye_{side}_{k}"] for k in range(6)]
        chains = {"upper": [(c[0], c[1]), (c[1], c[2]), (c[2], c[3])],
                  "lower": [(c[0], c[5]), (c[5], c[4]), (c[4], c[3])]}
        found = {}
        for chain, edges in chains.items():
            position = np.full(topology.vertex_count, np.nan)
            for e, (p, q) in enumerate(edges):
                wp = np.where(corners == p, bary, 0.0).sum(axis=1)
                wq = np.where(corners == q, bary, 0.0).sum(axis=1)
                on = (np.abs(wp + wq - 1.0) < 1e-9) & (wq > 1e-9) & ((wp > 1e-9) | (e < 2))
                position[on] = e + wq[on]
            # corners c0 (0) and c3 (3) excluded; the middle base points belong to one chain each
            keep = np.flatnonzero(np.isfinite(position) & (position > 1e-9) & (position < 3 - 1e-9))
            found[chain] = keep[np.argsort(position[keep])], np.round(np.sort(position[keep]), 6)
        (upper, up), (lower, lp) = found["upper"], found["lower"]
        if not np.array_equal(up, lp):
            raise ValueError(f"the {side} eye contour is not symmetric in base {base_name}")
        out[side] = (upper, lower)
    return out


def _close_lids(displacements: NDArray, neutral: NDArray, faces: NDArray, ict: IctShapes,
                source: NDArray, *, threshold: float = _LID_CHANGE) -> tuple[NDArray, dict]:
    """Make each shape's lid gap on the target follow ICT's (upper margin moved, spread smoothly).

    For a shape that changes ICT's lid gap by more than `threshold` (relative) at some margin pair,
    the target's upper margin vertex u is moved so that ``u - l = r (u0 - l0)``: l the transferred
    lower margin, u0 - l0 the target's rest gap, r ICT's gap ratio for that pair. The correction is
    spread harmonically over the lid and the eye opening, falling to zero at one eye width from the
    eye centre and on the lower margin. Returns the corrected displacements and the ratios used.
    """
    contours = lid_contours(ict.base_name, ict.levels)
    n = len(neutral)
    known = np.zeros(n, dtype=bool)
    values = np.zeros((len(displacements), n, 3))
    applied = np.zeros(len(displacements), dtype=bool)
    for side, (upper, lower) in contours.items():
        ring = np.concatenate([upper, lower])
        centre = neutral[ring].mean(axis=0)
        width = float(np.ptp(neutral[ring], axis=0).max())
        known |= np.linalg.norm(neutral - centre, axis=1) > width
        known[ring] = True
        rest_gap_ict = np.linalg.norm(ict.neutral[upper] - ict.neutral[lower], axis=1)
        shape_gap_ict = np.linalg.norm((ict.neutral[upper] + source[:, upper]) -
                                       (ict.neutral[lower] + source[:, lower]), axis=2)
        ratio = shape_gap_ict / np.maximum(rest_gap_ict, 1e-6)                   # (k, pairs)
        use = np.abs(ratio - 1.0).max(axis=1) > threshold
        applied |= use
        rest_gap = neutral[upper] - neutral[lower]
        wanted = neutral[lower][None] + displacements[:, lower] + ratio[:, :, None] * rest_gap[None]
        correction = wanted - (neutral[upper][None] + displacements[:, upper])
        values[np.ix_(np.flatnonzero(use), upper)] = correction[use]
    if not applied.any():
        return displacements, {}
    filler = HarmonicFill(faces, n)
    chosen = np.flatnonzero(applied)
    flat = values[chosen].transpose(1, 0, 2).reshape(n, -1)
    spread = filler.fill(flat, known).reshape(n, len(chosen), 3).transpose(1, 0, 2)
    out = displacements.copy()
    out[chosen] += spread
    return out, {int(k): True for k in chosen}


def _locality(magnitude: NDArray, faces: NDArray, threshold_mm: float, *, smoothing: int = 3) -> NDArray:
    """(k, n) weights in [0, 1]: ICT's motion `magnitude` (k, n) over `threshold_mm`, clipped, smoothed
    by `smoothing` umbrella passes (no seam where the weight starts), 1 wherever ICT moves more."""
    from facereg.geometry import vertex_adjacency

    adjacency = vertex_adjacency(faces, magnitude.shape[1]).tocsr()
    adjacency.setdiag(0)
    adjacency.eliminate_zeros()
    adjacency.data[:] = 1.0
    degree = np.asarray(adjacency.sum(axis=1)).ravel()
    weights = np.clip(magnitude / threshold_mm, 0.0, 1.0).T                      # (n, k)
    for _ in range(smoothing):
        weights = np.maximum(weights, (adjacency @ weights) / np.maximum(degree, 1.0)[:, None])
    return weights.T


def _name_rows(names: str, ict_names: Sequence[str]) -> tuple[list[str], NDArray[np.float64], list[str]]:
    """Output names, the (k, 53) matrix summing ICT shapes into them, and notes."""
    column = {n: j for j, n in enumerate(ict_names)}
    if names == "ict":
        return list(ict_names), np.eye(len(ict_names)), []
    if names != "arkit":
        raise ValueError(f"names must be one of {NAME_SETS}, got {names!r}")
    out, rows = [], []
    for name in ARKIT_NAMES:
        parts = ARKIT_FROM_ICT[name]
        if not parts:
            continue
        row = np.zeros(len(ict_names))
        row[[column[p] for p in parts]] = 1.0
        out.append(name)
        rows.append(row)
    notes = [f"{', '.join(ARKIT_ABSENT_IN_ICT)} absent: ICT-FaceKit has no tongue shape "
             f"({len(out)} of {len(ARKIT_NAMES)} ARKit shapes)"]
    return out, np.array(rows), notes


def build_rig(neutral: ArrayLike, faces: ArrayLike, *, names: str = "arkit", status: ArrayLike | None = None,
              uv: ArrayLike | None = None, face_uv: ArrayLike | None = None, texture: ArrayLike | None = None,
              shapes: IctShapes | None = None, base_name: str | None = None, levels: int | None = None,
              close_lids: bool = True, locality_mm: float = 0.1, opening_weight: float = OPENING_WEIGHT) -> Rig:
    """Carry ICT's expression shapes onto a registered neutral by deformation transfer.

    Parameters
    ----------
    neutral : (n, 3) float
        The target's registered neutral, mm, in its own frame.
    faces : (m, 3) int
        Its faces: a shipped registered topology (:func:`match_topology`).
    names : {"arkit", "ict"}
        ARKit's 52 names minus tongueOut (split shapes summed) or ICT's 53.
    status : (n,) uint8, optional
        The target's registration flags (sidecar): vertices off the scan weigh 0 in the frame fit.
    uv, face_uv, texture : optional
        Kept on the rig for export.
    shapes : IctShapes, optional
        ICT in this topology (default :func:`ict_shapes`, cached).
    base_name, levels : optional
        The topology, when known; found from `faces` otherwise.
    locality_mm : float
        Where ICT's (size-scaled) shape moves less than this, the transferred motion fades to zero
        (:func:`_locality`): the least-squares solve spreads a faint drift over the whole face
        (0.1-0.2 mm on the far side of a one-sided shape), which a one-sided shape must not have.
        0 keeps the plain solution.
    opening_weight : float
        Weight of the eye openings' triangles in the solve, relative to their area (1 = plain
        deformation transfer). ICT's opening triangles of a blink are squashed tenfold onto a lid
        unlike this face's opening, and at full weight that strain pulls the lid margins (the lower
        lid dropped 1.2 mm where ICT's stays): at 0.01 the lids follow the skin around them, the
        opening fills in between and the lid correction (`close_lids`) sets the gap.
    close_lids : bool
        Make the lid gap of every shape that opens or closes ICT's eyes follow ICT's gap ratio on
        this face (:func:`_close_lids`): deformation transfer alone leaves a blinking lid a third
        open, as the eye opening's triangles resist the compression.

    Returns
    -------
    Rig
    """
    neutral = np.asarray(neutral, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    if base_name is None or levels is None:
        base_name, levels = match_topology(faces)
    if shapes is None:
        shapes = ict_shapes(base=base_name, levels=levels)
    if shapes.neutral.shape != neutral.shape or not np.array_equal(shapes.faces, faces):
        raise DatasetError(f"ICT's shapes are in another topology ({len(shapes.neutral)} vertices) than the "
                           f"neutral ({len(neutral)}); register it with base {shapes.base_name}")
    if not np.all(np.isfinite(neutral)):
        raise DatasetError("the registered neutral has NaN or infinite coordinates; register it again")
    started = time.perf_counter()
    out_names, combine, notes = _name_rows(names, shapes.names)
    weights = vertex_weights(status)
    if weights is None or weights.sum() <= 0:
        weights = np.ones(len(neutral))
    # Frame: the similarity ICT -> target on the vertices the target's scan really has.
    fit = neutral_similarity(shapes.neutral, neutral, mask=weights)
    rotation = fit.rotation
    source_displacements = np.tensordot(combine, np.asarray(shapes.displacements, dtype=np.float64), axes=1)
    # R S R^T for every triangle, computed as the gradients of ICT rotated into this frame (the frames
    # are rotation-equivariant): one (n, 3) product per shape instead of two (m, 3, 3) ones.
    rotated_neutral = shapes.neutral @ rotation.T
    rotated_displacements = source_displacements @ rotation.T
    gradients = _gradients(rotated_neutral, rotated_neutral[None] + rotated_displacements, faces)
    in_opening = load_base(base_name).region_mask("eye_right", "eye_left")[subdivide(base_name, levels).face_parent]
    solver = GradientTransfer(neutral, faces, face_weights=np.where(in_opening, opening_weight, 1.0))
    # The free translation per component: the rotated, size-scaled ICT displacement (near zero
    # away from each shape, so local shapes stay local).
    anchor = rotated_displacements * fit.scale
    displacements = solver.solve(gradients, anchor, mask=weights)
    if locality_mm > 0:
        displacements *= _locality(np.linalg.norm(anchor, axis=2), faces, locality_mm)[:, :, None]
    if close_lids:
        displacements, _ = _close_lids(displacements, neutral, faces, shapes, source_displacements)
    seconds = time.perf_counter() - started
    return Rig(neutral, faces, out_names, displacements,
               None if uv is None else np.asarray(uv, dtype=np.float64),
               None if face_uv is None else np.asarray(face_uv, dtype=np.int64),
               None if texture is None else np.asarray(texture), base_name, int(levels), notes, seconds)


def rig_from_file(path: str | os.PathLike, *, names: str = "arkit", unit: str | None = None,
                  shapes: IctShapes | None = None) -> Rig:
    """:func:`build_rig` for a registered neutral OBJ (its ``.reg.npz`` sidecar's flags used when present).

    Raises
    ------
    InputFileError
        The file is missing or unreadable.
    DatasetError
        The mesh is not in a shipped registered topology.
    """
    from facereg.animation.person import load_registered_mesh, read_status

    path = Path(path)
    if not path.exists():
        raise InputFileError("file not found; give the registered neutral (.obj from facereg register)", path=path)
    mesh = load_registered_mesh(path, unit=unit)
    base_name, levels = match_topology(mesh.faces, path=path)
    status = read_status(path, mesh.vertex_count)
    return build_rig(mesh.vertices, mesh.faces, names=names, status=status, uv=mesh.uv, face_uv=mesh.face_uv,
                     texture=mesh.texture, shapes=shapes, base_name=base_name, levels=levels)


def write_rig_objs(folder: str | os.PathLike, rig: Rig) -> list[Path]:
    """``folder/neutral.obj`` and one ``folder/<name>.obj`` per shape at weight 1 (mm, the neutral's texture),
    plus ``folder/rig.json`` (names, topology, notes)."""
    from facereg.io import save_mesh
    from facereg.io.atomic import atomic_write_text

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = list(save_mesh(folder / "neutral.obj", rig.mesh()))
    shared_png = folder / "neutral.png"
    for name in rig.names:
        files = save_mesh(folder / f"{name}.obj", rig.mesh(name))
        png, mtl = folder / f"{name}.png", folder / f"{name}.mtl"
        if shared_png.is_file() and png in files and mtl in files:
            # one copy of the texture for all shapes: each material points at the neutral's image
            atomic_write_text(mtl, mtl.read_text().replace(png.name, shared_png.name))
            png.unlink()
            files = [f for f in files if f != png]
        written += files
    atomic_write_text(folder / "rig.json", json.dumps({"format": "facereg.rig", "names": rig.names,
                                                       "base_name": rig.base_name, "levels": rig.levels,
                                                       "notes": rig.notes}, indent=1) + "\n")
    return written + [folder / "rig.json"]


__all__ = ["IctShapes", "LID_PAIRS", "NAME_SETS", "Rig", "build_rig", "eye_opening_vertices", "ict_landmarks",
           "ict_registration", "ict_shapes", "lid_gaps", "match_topology", "rig_from_file", "write_rig_objs"]
