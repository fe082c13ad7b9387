"""Face Animation Parameter Units (FAPU) measured on a neutral face (doc section 3).

Each distance FAPU is 1/1024 of a reference distance between feature points, so a FAP value of 1024
moves a point by the whole reference distance; the angle unit AU is 1e-5 rad. The face must be in the
MPEG-4 frame (+x toward the face's left, +y up, +z forward), as for everything in :mod:`facereg.mpeg4`.
"""

from __future__ import annotations

from typing import Literal, Mapping, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg._validate import as_points
from facereg.errors import LandmarkFitError
from facereg.mpeg4.tables import (ANGLE_UNIT_RAD, FAPS, FAPU_STEPS, IBUG68_DERIVED_FP, IBUG68_TO_FP)

# A horizontal reference (pupils, lip corners) more than this far from the x axis means the face is
# not in the MPEG-4 frame; an axis-projected FAPU would then be too small.
_MAX_TILT_DEG = 30.0
# Reference distances below this are degenerate (closed eyes, collapsed landmarks), not small faces.
_MIN_DISTANCE_MM = 0.5


class Fapu(NamedTuple):
    """FAPU reference distances of one face, in mm (FAPU = distance / 1024), and the angle unit.

    ``notes`` records how the distances were measured (e.g. the surrogate used for 2.2).
    """

    es0_mm: float      # eye separation, pupil to pupil
    irisd0_mm: float   # iris diameter = upper to lower eyelid
    ens0_mm: float     # eye-nose separation
    mns0_mm: float     # mouth-nose separation
    mw0_mm: float      # mouth width
    au_rad: float = ANGLE_UNIT_RAD
    notes: tuple[str, ...] = ()

    @property
    def ES(self) -> float:      # noqa: N802 - the standard's names
        return self.es0_mm / FAPU_STEPS

    @property
    def IRISD(self) -> float:   # noqa: N802
        return self.irisd0_mm / FAPU_STEPS

    @property
    def ENS(self) -> float:     # noqa: N802
        return self.ens0_mm / FAPU_STEPS

    @property
    def MNS(self) -> float:     # noqa: N802
        return self.mns0_mm / FAPU_STEPS

    @property
    def MW(self) -> float:      # noqa: N802
        return self.mw0_mm / FAPU_STEPS

    @property
    def AU(self) -> float:      # noqa: N802
        return self.au_rad

    def unit(self, name: str) -> float:
        """Size of one unit of FAPU `name` ("MNS", ..., "AU"): mm, or rad for AU."""
        if name not in ("ES", "IRISD", "ENS", "MNS", "MW", "AU"):
            raise ValueError(f"unknown FAPU {name!r}")
        return float(getattr(self, name))

    def per_fap(self) -> NDArray[np.float64]:
        """(68,) size of one unit of each FAP: mm for distance FAPs, rad for angle FAPs, a fraction
        of IRISD0 for the pupil scale FAPs 29/30; 0 for the high-level FAPs 1 and 2."""
        return np.array([0.0 if fap.fapu is None else self.unit(fap.fapu) for fap in FAPS.values()])

    def to_model_units(self, fap_amplitudes: ArrayLike) -> NDArray[np.float64]:
        """FAP values (..., 68) in FAPU -> mm (distance FAPs) or rad (angle FAPs); FAPs 1, 2 -> 0."""
        amplitudes = np.asarray(fap_amplitudes, dtype=np.float64)
        if amplitudes.shape[-1:] != (68,):
            raise ValueError(f"fap_amplitudes must have shape (..., 68), got {amplitudes.shape}")
        return amplitudes * self.per_fap()


def _need(points: Mapping[str, NDArray], ids: tuple[str, ...], what: str) -> None:
    missing = [fp for fp in ids if fp not in points]
    if missing:
        raise LandmarkFitError(f"{what} needs feature points {', '.join(ids)}; missing "
                               f"{', '.join(missing)} (locate them on the neutral face, e.g. from iBUG-68 "
                               "landmarks with feature_points_from_ibug68)")


def _as_fp_dict(feature_points_mm: Mapping[str, ArrayLike]) -> dict[str, NDArray[np.float64]]:
    points = {}
    for fp, value in feature_points_mm.items():
        array = np.asarray(value, dtype=np.float64)
        if array.shape != (3,):
            raise ValueError(f"feature point {fp} must have shape (3,), got {array.shape}")
        if not np.isfinite(array).all():
            raise LandmarkFitError(f"feature point {fp} has NaN or infinite coordinates")
        points[str(fp)] = array
    return points


def measure_fapu(feature_points_mm: Mapping[str, ArrayLike], *,
                 metric: Literal["axis", "euclidean"] = "axis") -> Fapu:
    """Measure the five FAPU reference distances on a neutral face (doc section 3).

    Parameters
    ----------
    feature_points_mm : dict of str -> (3,) float
        Feature point id ("3.5") -> position in mm, the face in the MPEG-4 frame (+x the face's left,
        +y up, +z forward) with the neutral-face conditions (eyes open, lips closed). Needed: 3.5, 3.6,
        3.1 and 3.3 and/or 3.2 and 3.4, 9.15, 8.3, 8.4, and 2.2 or (closed mouth) its surrogate.
    metric : {"axis", "euclidean"}
        "axis" (the standard): ES0 and MW0 along x, IRISD0, ENS0 and MNS0 along y. "euclidean": 3D
        distances as the Xface editor and HMI measure them (independent of a small misalignment).

    Returns
    -------
    Fapu
        ES0 = 3.5.x - 3.6.x; IRISD0 = 3.1.y - 3.3.y (mean with 3.2.y - 3.4.y when both eyes are given);
        ENS0 = y of the pupils' midpoint - 9.15.y (the standard uses 3.5 alone; equal on a level face);
        MNS0 = 9.15.y - 2.2.y, where a closed-mouth scan without 2.2 uses the midpoint of the lip
        corners 8.3 and 8.4 (the neutral lip line is at their height, doc 1; Xface does the same);
        MW0 = 8.3.x - 8.4.x.

    Raises
    ------
    LandmarkFitError
        A needed point is missing or not finite; the face is mirrored or not in the MPEG-4 frame; a
        distance is degenerate (e.g. eyes closed: IRISD0 near 0).
    """
    if metric not in ("axis", "euclidean"):
        raise ValueError(f"metric must be 'axis' or 'euclidean', got {metric!r}")
    points = _as_fp_dict(feature_points_mm)
    _need(points, ("3.5", "3.6", "9.15", "8.3", "8.4"), "FAPU")
    eye_pairs = [(top, bottom) for top, bottom in (("3.1", "3.3"), ("3.2", "3.4"))
                 if top in points and bottom in points]
    if not eye_pairs:
        _need(points, ("3.1", "3.3"), "IRISD0")
    notes = []
    if "2.2" in points:
        mouth = points["2.2"]
    else:
        mouth = 0.5 * (points["8.3"] + points["8.4"])
        notes.append("MNS0 to the midpoint of the lip corners 8.3/8.4 (no 2.2 given)")

    def horizontal(a: str, b: str, name: str) -> float:
        vector = points[a] - points[b]
        length = float(np.linalg.norm(vector))
        if length < _MIN_DISTANCE_MM:
            raise LandmarkFitError(f"{name} is degenerate: feature points {a} and {b} are "
                                   f"{length:.3g} mm apart")
        if vector[0] <= 0:
            raise LandmarkFitError(f"{name}: feature point {a} (the face's left) is not at +x of {b}; "
                                   "the face is mirrored or not in the MPEG-4 frame (+x = face's left, "
                                   "+y up, +z forward)")
        tilt = float(np.degrees(np.arccos(min(1.0, vector[0] / length))))
        if metric == "axis" and tilt > _MAX_TILT_DEG:
            raise LandmarkFitError(f"{name}: {a}-{b} is {tilt:.0f} degrees off the x axis; align the "
                                   "face to the MPEG-4 frame first (or use metric='euclidean')")
        return float(vector[0]) if metric == "axis" else length

    def vertical(top: NDArray, bottom: NDArray, name: str, what: str) -> float:
        vector = top - bottom
        value = float(vector[1]) if metric == "axis" else float(np.linalg.norm(vector))
        if vector[1] <= 0 or value < _MIN_DISTANCE_MM:
            raise LandmarkFitError(f"{name} is degenerate: {what} is {vector[1]:.3g} mm (must be "
                                   "positive; is the face upside down or not neutral?)")
        return value

    es0 = horizontal("3.5", "3.6", "ES0")
    mw0 = horizontal("8.3", "8.4", "MW0")
    irisd0 = float(np.mean([vertical(points[t], points[b], "IRISD0",
                                     f"the height of upper eyelid {t} above lower eyelid {b}")
                            for t, b in eye_pairs]))
    pupils = 0.5 * (points["3.5"] + points["3.6"])
    ens0 = vertical(pupils, points["9.15"], "ENS0", "the height of the pupils above the nose bottom 9.15")
    mns0 = vertical(points["9.15"], mouth, "MNS0", "the height of the nose bottom 9.15 above the mouth")
    return Fapu(es0_mm=es0, irisd0_mm=irisd0, ens0_mm=ens0, mns0_mm=mns0, mw0_mm=mw0, notes=tuple(notes))


def feature_points_from_ibug68(landmarks_mm: ArrayLike) -> dict[str, NDArray[np.float64]]:
    """MPEG-4 feature points from 68 iBUG landmarks (doc 2.1, plus pupils and lid middles by our rule).

    Parameters
    ----------
    landmarks_mm : (68, 3) float
        iBUG-68 landmarks in mm, row i = iBUG landmark i + 1.

    Returns
    -------
    dict of str -> (3,) float
        The 25 direct correspondences of :data:`~facereg.mpeg4.tables.IBUG68_TO_FP` and the estimates
        of :data:`~facereg.mpeg4.tables.IBUG68_DERIVED_FP` (3.1-3.6).
    """
    landmarks = as_points(landmarks_mm, name="landmarks_mm", count=68)
    points = {fp: landmarks[number - 1].copy() for number, fp in IBUG68_TO_FP.items()}
    for fp, numbers in IBUG68_DERIVED_FP.items():
        points[fp] = landmarks[np.asarray(numbers) - 1].mean(axis=0)
    return points
