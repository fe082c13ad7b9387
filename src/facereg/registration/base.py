"""Base models: a triangulation over the landmarks that subdivision refines (paper Sec. III-B).

A base model lists its points in a fixed order, each either a landmark (by name) or a *derived*
point: an affine combination of landmarks (weights summing to 1, so the rule commutes with any
similarity transform and works in every frame and unit). Derived points cover the parts of the
face no landmark reaches: a forehead row above the brows, the cheeks and the chin. Triangles index
the points and are oriented counter-clockwise seen from the front, so their normals point out of
the face.

Shipped models (``src/facereg/data/base_<scheme>.json``), designed on the menpo3d template:

* ``ibug68``: 68 landmarks + 18 derived points, 134 triangles. Lips are covered by strips between
  the outer and inner lip contours, each mouth corner by one lip triangle to the outer corner
  (``lip_outer_06, lip_inner_4, lip_outer_07`` on the subject's left, ``lip_outer_00,
  lip_inner_0, lip_outer_01`` on the right; the latter stands on edge on many faces, so fold-overs
  there are checked against its neighbours', see
  :func:`facereg.registration.quality.fold_reference_normals`); the inner contour (the mouth
  opening) is a hole, so no triangle bridges an open mouth (surprise, fear). Closing the two
  slivers of opening beside the inner corners by base triangles (``lip_outer_00, lip_inner_7,
  lip_inner_0`` and ``lip_outer_06, lip_inner_3, lip_inner_4``) was tried and dropped: the inner
  corner lies almost on the line between the other two, so those triangles are degenerate and
  their fine triangles turned over (james 0 -> 22 fold-overs, the template 4 -> 15); the slivers are
  closed in the registration instead (:func:`facereg.registration.mouth.close_corner_slivers`). Eyes are covered by
  triangles inside the eye contour: a scan has a surface there (lids or eyeball) and the
  registration stays closed; those triangles carry the region ``eye_right``/``eye_left`` so later
  steps can mask them.
* ``facereg48``: the 48 landmarks of the paper + the same 18 derived points, 100 triangles. It has
  no inner-lip landmarks, so the whole outer lip contour is left open: a triangle across the lips
  would land in the gap of an open mouth.

Derived points (same rules in both models, using only landmarks of the 48-point scheme):

* ``forehead_<side>_<i>`` and ``forehead_center``: from points expressions hardly move (the brows
  rise in surprise, the forehead skin much less): the eye-corner line at the lateral position of
  each brow point (outer corner + t (inner corner - outer corner), t = -0.35, -0.08, 0.25, 0.6, 1.0
  from the outer brow end; the centre at the midpoint of the inner corners), raised by
  k (mean of the four eye corners - ``nose_base_2``), k = 0.9 at the outer ends, else 1: a row
  about 20 mm above the brows;
* ``cheek_right``/``cheek_left``: centroid of ``jaw_02``/``jaw_14``, ``nose_base_0``/``nose_base_4``
  and the lower outer eyelid point ``eye_right_5``/``eye_left_4``;
* ``cheek_right_low``/``cheek_left_low``: midpoint of ``jaw_04``/``jaw_12`` and the mouth corner;
* ``chin``, ``chin_right``, ``chin_left``: midpoints of ``lip_outer_09/11/07`` and ``jaw_08/06/10``.

Derived points generally lie off the scan; :func:`facereg.registration.register` projects them
onto the scan along the face's frontal axis before subdividing (a point whose ray misses the scan,
e.g. a forehead cut by the field of view, is flagged OUTSIDE and put at the depth of the scan
around or beside it, keeping its position across the face).
Landmarks farther than ``landmark_tolerance_mm`` (2 mm) from the scan are flagged OUTSIDE too.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cache
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from facereg.errors import InputFileError, LandmarkFitError

FORMAT_NAME = "facereg.base"
FORMAT_VERSION = 1

#: Region label of every base triangle: 'face', 'lips', 'eye_right' or 'eye_left'.
REGIONS = ("face", "lips", "eye_right", "eye_left")


@dataclass(frozen=True, eq=False)
class BaseModel:
    """A base triangulation over landmark-defined points.

    Attributes
    ----------
    name : str
        E.g. 'base_ibug68'.
    scheme : str
        Landmark scheme the model was designed for ('ibug68', 'facereg48'); any landmark set
        containing the landmark names of :attr:`required_landmarks` works.
    point_names : tuple of str, (b,)
        Base points in their fixed order; the first b vertices of every registration.
    point_weights : tuple of dict, (b,)
        Rule per point: ``{landmark_name: weight}``, weights summing to 1 (a landmark is ``{name: 1}``).
    triangles : (t, 3) int64
        Triangles over the points, counter-clockwise seen from the front.
    regions : tuple of str, (t,)
        Region label per triangle (see :data:`REGIONS`).
    description : str
    """

    name: str
    scheme: str
    point_names: tuple[str, ...]
    point_weights: tuple[dict, ...]
    triangles: NDArray[np.int64]
    regions: tuple[str, ...]
    description: str = ""
    notes: dict = field(default_factory=dict, repr=False)

    def __post_init__(self):
        triangles = np.array(self.triangles, dtype=np.int64).reshape(-1, 3)
        b = len(self.point_names)
        if len(self.point_weights) != b:
            raise ValueError(f"{len(self.point_weights)} rules for {b} points")
        if triangles.size and (triangles.min() < 0 or triangles.max() >= b):
            raise ValueError(f"triangles index out of range [0, {b})")
        if len(self.regions) != len(triangles):
            raise ValueError(f"{len(self.regions)} regions for {len(triangles)} triangles")
        for name, weights in zip(self.point_names, self.point_weights):
            if abs(sum(weights.values()) - 1.0) > 1e-6:
                raise ValueError(f"weights of base point {name!r} sum to {sum(weights.values())}, not 1")
        triangles.flags.writeable = False
        object.__setattr__(self, "triangles", triangles)
        object.__setattr__(self, "point_names", tuple(self.point_names))
        object.__setattr__(self, "point_weights", tuple(dict(w) for w in self.point_weights))
        object.__setattr__(self, "regions", tuple(self.regions))

    @property
    def point_count(self) -> int:
        return len(self.point_names)

    @property
    def required_landmarks(self) -> tuple[str, ...]:
        """Landmark names the rules use, in first-use order."""
        seen: dict[str, None] = {}
        for weights in self.point_weights:
            seen.update(dict.fromkeys(weights))
        return tuple(seen)

    @property
    def derived_mask(self) -> NDArray[np.bool_]:
        """(b,) True for derived points (not a single landmark)."""
        return np.array([len(w) > 1 or next(iter(w)) != n
                         for n, w in zip(self.point_names, self.point_weights)])

    def weight_matrix(self) -> NDArray[np.float64]:
        """(b, k) matrix W with base positions = W @ landmark positions (k = required landmarks)."""
        column = {name: j for j, name in enumerate(self.required_landmarks)}
        matrix = np.zeros((self.point_count, len(column)))
        for i, weights in enumerate(self.point_weights):
            for name, w in weights.items():
                matrix[i, column[name]] += w
        return matrix

    def point_positions(self, landmarks) -> NDArray[np.float64]:
        """(b, 3) base point positions (mm) from a :class:`~facereg.io.landmarks.Landmarks`.

        Raises LandmarkFitError when a landmark the rules need is missing.
        """
        missing = [n for n in self.required_landmarks if n not in landmarks.names]
        if missing:
            raise LandmarkFitError(
                f"base model {self.name} needs landmarks {', '.join(missing[:5])}"
                f"{' ...' if len(missing) > 5 else ''}; use a base for scheme {landmarks.scheme!r} "
                "or landmarks of scheme " + self.scheme)
        positions = landmarks.subset(self.required_landmarks).positions
        return self.weight_matrix() @ positions

    def region_mask(self, *regions: str) -> NDArray[np.bool_]:
        """(t,) True for base triangles whose region is one of `regions`."""
        return np.isin(np.array(self.regions), regions)

    def schematic_layout(self) -> NDArray[np.float64]:
        """(b, 2) frontal position of every point (mm, x to the subject's left, y up) on the
        schematic face of :func:`facereg.schemes.schematic_ibug68_mm`: no base triangle folds over
        it, so it serves as the shared UV layout, for zones, plots and tests."""
        from facereg.io.landmarks import Landmarks
        from facereg.schemes import SCHEMES, schematic_ibug68_mm

        flat = schematic_ibug68_mm()[list(SCHEMES[self.scheme].ibug_index)]
        landmarks = Landmarks.from_scheme(self.scheme, np.column_stack([flat, np.zeros(len(flat))]))
        return self.point_positions(landmarks)[:, :2]

    def to_json(self) -> dict:
        points = []
        for name, weights in zip(self.point_names, self.point_weights):
            if len(weights) == 1 and next(iter(weights)) == name:
                points.append({"name": name, "landmark": name})
            else:
                entry = {"name": name, "weights": weights}
                if name in self.notes:
                    entry["note"] = self.notes[name]
                points.append(entry)
        return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "name": self.name,
                "scheme": self.scheme, "description": self.description, "points": points,
                "triangles": self.triangles.tolist(), "regions": list(self.regions)}


def _from_json(doc: dict, *, path: Path | None) -> BaseModel:
    try:
        if doc.get("format") != FORMAT_NAME:
            raise KeyError("format")
        names, weights, notes = [], [], {}
        for point in doc["points"]:
            names.append(str(point["name"]))
            if "landmark" in point:
                weights.append({str(point["landmark"]): 1.0})
            else:
                weights.append({str(k): float(v) for k, v in point["weights"].items()})
            if "note" in point:
                notes[names[-1]] = point["note"]
        triangles = np.asarray(doc["triangles"], dtype=np.int64)
        regions = doc.get("regions") or ["face"] * len(triangles)
        return BaseModel(str(doc.get("name", path.stem if path else "base")), str(doc.get("scheme", "custom")),
                         tuple(names), tuple(weights), triangles, tuple(regions),
                         str(doc.get("description", "")), notes)
    except (KeyError, TypeError, ValueError) as exc:
        raise InputFileError(f"not a facereg base model ({exc}); expected format {FORMAT_NAME!r} with "
                             "points, triangles and regions", path=path) from None


@cache
def _shipped(scheme: str) -> BaseModel:
    text = resources.files("facereg").joinpath("data", f"base_{scheme}.json").read_text()
    return _from_json(json.loads(text), path=None)


def load_base(base: "str | Path | BaseModel" = "ibug68") -> BaseModel:
    """A base model: a shipped one by scheme name ('ibug68', 'facereg48') or a JSON file.

    Parameters
    ----------
    base : str, Path or BaseModel
        'ibug68' / 'facereg48' (or 'base_ibug68' ...) for the shipped models, else a path to a
        ``facereg.base`` JSON file. A BaseModel is returned unchanged.
    """
    if isinstance(base, BaseModel):
        return base
    key = str(base).removeprefix("base_")
    if key in ("ibug68", "facereg48"):
        return _shipped(key)
    path = Path(base)
    if not path.is_file():
        raise InputFileError("base model not found; give 'ibug68', 'facereg48' or a base JSON file",
                             path=path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputFileError(f"cannot read base model: {exc}", path=path) from None
    return _from_json(doc, path=path)


def base_for_landmarks(landmarks) -> BaseModel:
    """The shipped base model matching a landmark set: ibug68 when all 68 are there, else facereg48."""
    if all(n in landmarks.names for n in _shipped("ibug68").required_landmarks):
        return _shipped("ibug68")
    return _shipped("facereg48")


def save_base(path: Path | str, base: BaseModel) -> None:
    """Write a base model as ``facereg.base`` JSON."""
    from facereg.io.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(base.to_json(), indent=1) + "\n")
