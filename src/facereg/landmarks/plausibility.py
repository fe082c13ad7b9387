"""Does a landmarking run look like it found a face? Scores from the run itself, no statistics data.

Three kinds of evidence, each with a bound a real face meets (thresholds measured, see
``check``; the module keeps no statistics from any data set):

* **Fit** (:class:`facereg.landmarks.align.Alignment`): after the similarity ICP, the share of
  the model's face samples within 3 mm of the input (`coverage`) and the median distance of the
  model's nose (within 12 mm of its tip) to the input (`nose_gap_mm`): a face region laid on a
  scalp, a shoulder, a sphere or a cube leaves the nose in the air. And the protrusion of the
  input at the found nose tip (`nose_height_mm`, the measure of :mod:`facereg.landmarks.init`).
* **Configuration**: the Procrustes distance (similarity, no reflection) of the found landmarks
  to the model's, relative to the model configuration's RMS radius (`shape_distance`), over the
  landmarks found *visible* (an invisible one keeps the deformed model's position, which says
  nothing about the scan): all of them (bound 0.13) and the brows, nose and eyes alone, trimmed
  to their best-fitting 75 % (bound 0.10; an expression moves them least, and a few occluded
  points snapped onto the wrong surface of a profile scan should not refuse a face that is
  right elsewhere).

  Measured on the widened benchmark (seed 0; 69 pairs, every 5th of protocol II and III, up to
  4 alignment hypotheses each, 183 runs): runs that landed (NME <= 15 %, 71) reach 0.123 (all,
  a surprise mouth) and 0.093 (rigid part, trimmed, across people); runs that did not (112)
  start at 0.124 and 0.093, and none passes both bounds with the coverage and nose-gap tests.
  The previous single bound (0.25 on all 68 points, invisible ones included) passed 7 of the
  wrong runs: faces laid upside down or on the back of a head (NME 50-170 %, Procrustes
  0.13-0.24: the deformation bends the model to any smooth surface without breaking its shape
  much), all beside a profile scan, and refused two right ones (an en-en/ex-ex ratio and a
  nose-tip protrusion of 5.7 mm read from invisible points or at a profile's silhouette: the
  protrusion bound is 4 mm now, anthropometry uses visible points only).
* **Anthropometry** (iBUG-68 names only): biocular width ex-ex (iBUG 36-45) in mm and the
  ratios en-en / ex-ex (39-42), ch-ch / ex-ex (48-54), n-sn / ex-ex (27-33). The bands are
  Farkas's adult norms (Farkas 1994, *Anthropometry of the Head and Face*: ex-ex ~88-91 mm, en-en
  ~32-33 mm, ch-ch ~50-55 mm, n-sn ~51-55 mm, SDs 2-4 mm) widened to about +-5 SD and for
  expressions (a smile widens the mouth by ~20 mm, a pucker narrows it) and children.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg import geometry

# name pairs (iBUG 68) and the accepted band of each measure
_EXEX = ("eye_right_0", "eye_left_3")          # 36, 45 exocanthion
_ENEN = ("eye_right_3", "eye_left_0")          # 39, 42 endocanthion
_CHCH = ("lip_outer_00", "lip_outer_06")       # 48, 54 cheilion
_NSN = ("nose_bridge_0", "nose_base_2")        # 27, 33 (sellion ~ nasion) - subnasale
EXEX_MM = (60.0, 125.0)
RATIO_BANDS = {"en-en/ex-ex": (0.24, 0.50), "ch-ch/ex-ex": (0.30, 1.00), "n-sn/ex-ex": (0.30, 0.90)}
MIN_COVERAGE = 0.42
MAX_NOSE_GAP_MM = 12.0
MAX_SHAPE_DISTANCE = 0.13
MAX_RIGID_SHAPE_DISTANCE = 0.10
RIGID_KEEP = 0.75
_RIGID_PREFIXES = ("brow_", "nose_", "eye_")   # the landmarks expressions move least
MIN_NOSE_HEIGHT_MM = 4.0
_NOSE_TIP = "nose_bridge_3"


class Plausibility(NamedTuple):
    plausible: bool
    coverage: float          # share of model face samples within 3 mm of the input after the similarity
    nose_gap_mm: float       # median distance of the model's nose (12 mm round its tip) to the input (nan: no tip)
    shape_distance: float    # Procrustes distance of the found configuration to the model's (relative)
    measures: dict           # anthropometric measures (mm or ratios), iBUG-68 only
    reason: str              # why not plausible ("" when plausible)


def shape_distance(found: ArrayLike, model: ArrayLike, *, keep: float = 1.0) -> float:
    """Procrustes distance (similarity, no reflection) of `found` (k, 3) to `model` (k, 3): RMS
    residual over the model configuration's RMS radius. With `keep` < 1 the fit is redone on
    the `keep` share of the landmarks with the smallest residuals, and the RMS is over those
    (a few points the scan did not show, put on the wrong surface, do not make a face
    implausible; a face laid on the wrong part of a head is off everywhere)."""
    found = np.asarray(found, dtype=np.float64)
    model = np.asarray(model, dtype=np.float64)
    chosen = np.arange(len(found))
    for _ in range(2 if keep < 1.0 else 1):
        fit = geometry.similarity_align(found[chosen], model[chosen], allow_scale=True)
        residual = np.linalg.norm(fit.scale * found @ fit.rotation.T + fit.translation - model, axis=1)
        if keep < 1.0 and chosen.size == len(found):
            chosen = np.argsort(residual)[:max(3, int(round(keep * len(found))))]
        else:
            break
    centred = model[chosen] - model[chosen].mean(axis=0)
    radius = np.sqrt(np.mean(np.sum(centred ** 2, axis=1)))
    return float(np.sqrt(np.mean(residual[chosen] ** 2)) / max(radius, 1e-9))


def configuration_distances(names, found: ArrayLike, model: ArrayLike, visible: ArrayLike | None = None
                            ) -> tuple[float, float]:
    """Procrustes distances (:func:`shape_distance`) of the found landmarks (k, 3) to the model's
    (k, 3) over the `visible` ones (all when fewer than 6): all of them, and the brows, nose
    and eyes alone (the rigid part; all visible when fewer than 6 of those, e.g. other
    schemes)."""
    found = np.asarray(found, dtype=np.float64)
    model = np.asarray(model, dtype=np.float64)
    seen = np.ones(len(names), dtype=bool) if visible is None else np.asarray(visible, dtype=bool)
    if seen.sum() < 6:
        seen = np.ones(len(names), dtype=bool)
    rigid = seen & np.array([n.startswith(_RIGID_PREFIXES) for n in names], dtype=bool)
    if rigid.sum() < 6:
        rigid = seen
    return (shape_distance(found[seen], model[seen]),
            shape_distance(found[rigid], model[rigid], keep=RIGID_KEEP))


def anthropometry(names, positions: ArrayLike, visible: ArrayLike | None = None) -> dict:
    """The measures of the module docstring that `names` allow (empty for other schemes), from
    the `visible` (k,) bool landmarks only (default all)."""
    seen = np.ones(len(names), dtype=bool) if visible is None else np.asarray(visible, dtype=bool)
    index = {n: i for i, (n, s) in enumerate(zip(names, seen)) if s}
    positions = np.asarray(positions, dtype=np.float64)

    def length(pair):
        return float(np.linalg.norm(positions[index[pair[0]]] - positions[index[pair[1]]]))

    if not all(n in index for n in _EXEX):
        return {}
    exex = length(_EXEX)
    out = {"ex-ex_mm": exex}
    for key, pair in (("en-en/ex-ex", _ENEN), ("ch-ch/ex-ex", _CHCH), ("n-sn/ex-ex", _NSN)):
        if all(n in index for n in pair):
            out[key] = length(pair) / max(exex, 1e-9)
    return out


def nose_gap(model_mesh, model_landmarks, input_mesh, matrix: NDArray, *, radius_mm: float = 12.0) -> float:
    """Median distance (mm) from the model vertices within `radius_mm` of its nose tip, moved by
    `matrix` (4, 4), to the input's nearest vertices; nan without a nose-tip landmark."""
    names = tuple(model_landmarks.names)
    if _NOSE_TIP not in names:
        return float("nan")
    from facereg.landmarks.memo import memoised, points_key

    tip = np.asarray(model_landmarks.positions, dtype=np.float64)[names.index(_NOSE_TIP)]

    def around_tip():   # depends on the model alone: once per model (and on disk with a cached one)
        near = np.linalg.norm(model_mesh.vertices - tip, axis=1) <= radius_mm
        return model_mesh.vertices[near][:: max(1, int(near.sum()) // 400)]

    points = memoised(model_mesh, f"nose-gap:{radius_mm!r}:{points_key(tip)}", around_tip)
    if len(points) == 0:
        return float("nan")
    return float(np.median(input_mesh.kdtree.query(geometry.transform_points(points, matrix))[0]))


def nose_height(input_mesh, tip: ArrayLike, *, radius_mm: float = 35.0, near_mm: float = 8.0) -> float:
    """Protrusion (mm) of the input at the found nose tip `tip` (3,): the largest height of the
    nose-tip candidates' measure (:func:`facereg.landmarks.init.protrusion`, input thinned to 5 mm)
    among the sample points within `near_mm` of it (nan: none)."""
    from facereg.landmarks.align import thin_vertices
    from facereg.landmarks.init import protrusion

    tip = np.asarray(tip, dtype=np.float64)
    index = thin_vertices(input_mesh, 5.0)
    points = input_mesh.vertices[index]
    # the heights within near_mm of the tip depend on the points within radius_mm of those only
    around = np.linalg.norm(points - tip, axis=1) <= near_mm + radius_mm + 1.0
    points, index = points[around], index[around]
    near = np.linalg.norm(points - tip, axis=1) <= near_mm
    if not near.any():
        return float("nan")
    height, _ = protrusion(points, input_mesh.vertex_normals[index], radius_mm=radius_mm)
    return float(np.max(height[near]))


def _fit_reasons(alignment, nose: float) -> list[str]:
    reasons = []
    if alignment.inlier_fraction < MIN_COVERAGE:
        reasons.append(f"only {alignment.inlier_fraction:.0%} of the model face lies on the scan")
    if np.isfinite(nose) and nose > MAX_NOSE_GAP_MM:
        reasons.append(f"no nose under the model's (median gap {nose:.0f} mm)")
    return reasons


def fit_reason(model_mesh, model_landmarks, input_mesh, alignment) -> str:
    """The part of :func:`check` that needs only the similarity fit (coverage, nose gap): why
    it is implausible, "" when it may be a face. Cheap; a run can stop here."""
    nose = nose_gap(model_mesh, model_landmarks, input_mesh, alignment.matrix)
    return "; ".join(_fit_reasons(alignment, nose))


def check(model_mesh, model_landmarks, input_mesh, alignment, found_positions: ArrayLike, *,
          visible: ArrayLike | None = None) -> Plausibility:
    """Plausibility of one run: `alignment` (model -> input) and the landmarks it found (k, 3) mm.

    `visible` (k,) bool: the landmarks with scan surface under them (``extras["visible"]`` of
    the run). The configuration and the anthropometry use only those (at least 6; all when
    fewer): an invisible landmark keeps the deformed model's position, which says nothing about
    the scan, and on a profile scan half the face is such points (measured below)."""
    names = tuple(model_landmarks.names)
    found = np.asarray(found_positions, dtype=np.float64)
    seen = np.ones(len(names), dtype=bool) if visible is None else np.asarray(visible, dtype=bool)
    if seen.sum() < 6:
        seen = np.ones(len(names), dtype=bool)
    nose = nose_gap(model_mesh, model_landmarks, input_mesh, alignment.matrix)
    tip_seen = _NOSE_TIP in names and seen[names.index(_NOSE_TIP)]
    height = nose_height(input_mesh, found[names.index(_NOSE_TIP)]) if tip_seen else float("nan")
    distance, rigid_distance = configuration_distances(names, found, model_landmarks.positions, seen)
    measures = anthropometry(names, found, seen)
    reasons = _fit_reasons(alignment, nose)
    if np.isfinite(height) and height < MIN_NOSE_HEIGHT_MM:
        reasons.append(f"the nose tip found protrudes {height:.0f} mm")
    if distance > MAX_SHAPE_DISTANCE:
        reasons.append(f"landmark configuration {distance:.2f} from the model's (Procrustes)")
    if rigid_distance > MAX_RIGID_SHAPE_DISTANCE:
        reasons.append(f"eyes, nose and brows {rigid_distance:.2f} from the model's (Procrustes)")
    if "ex-ex_mm" in measures and not EXEX_MM[0] <= measures["ex-ex_mm"] <= EXEX_MM[1]:
        reasons.append(f"eyes {measures['ex-ex_mm']:.0f} mm apart")
    for key, (low, high) in RATIO_BANDS.items():
        if key in measures and not low <= measures[key] <= high:
            reasons.append(f"{key} = {measures[key]:.2f}")
    measures["nose_height_mm"] = height
    measures["rigid_shape_distance"] = rigid_distance
    return Plausibility(not reasons, float(alignment.inlier_fraction), nose, distance, measures, "; ".join(reasons))
