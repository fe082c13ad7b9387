"""Landmark files: facereg JSON, MeshLab PickedPoints (.pp) and menpo LJSON (.ljson).

Positions inside are millimetres in the mesh's frame. ``.pp`` and ``.ljson`` files carry positions
in the unit of the mesh they were picked on: readers take that unit (or guess it from the spread of
the points) and writers take the unit to write in, so that a file still overlays its mesh in
MeshLab or menpo. Every reader returns iBUG order for iBUG-68 files, whatever order the file lists
its groups in (menpo3d's ``james.ljson`` lists eyes before brows).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.errors import InputFileError, LandmarkFitError
from facereg.io.atomic import atomic_write_text
from facereg.schemes import IBUG68_NAMES, SCHEMES, get_scheme, scheme_for_count
from facereg.units import MM_PER_UNIT, guess_unit, normalize_unit

FORMAT_NAME = "facereg.landmarks"
FORMAT_VERSION = 1
LANDMARK_SUFFIXES = (".json", ".pp", ".ljson")


@dataclass(frozen=True, eq=False)
class Landmarks:
    """A set of named landmarks on one mesh.

    Attributes
    ----------
    scheme : str
        'ibug68', 'facereg48' or 'custom'.
    names : tuple of str, (k,)
    positions : (k, 3) float64
        Positions in mm, in the mesh's frame.
    vertex_index : (k,) int64
        Nearest mesh vertex, -1 where unknown.
    pinned : (k,) bool
        Landmarks the matcher must keep where they are.
    extras : dict of str -> (k,) or (k, d) array
        Per-landmark extra values (matching costs, confidence, visibility).
    """

    scheme: str
    names: tuple[str, ...]
    positions: NDArray[np.float64]
    vertex_index: NDArray[np.int64] | None = None
    pinned: NDArray[np.bool_] | None = None
    extras: dict = field(default_factory=dict)

    def __post_init__(self):
        positions = np.array(self.positions, dtype=np.float64).reshape(-1, 3)
        k = len(positions)
        if len(self.names) != k:
            raise ValueError(f"{len(self.names)} names for {k} positions")
        vertex_index = (np.full(k, -1, dtype=np.int64) if self.vertex_index is None
                        else np.array(self.vertex_index, dtype=np.int64).reshape(k))
        pinned = (np.zeros(k, dtype=bool) if self.pinned is None
                  else np.array(self.pinned, dtype=bool).reshape(k))
        for name, array in (("positions", positions), ("vertex_index", vertex_index), ("pinned", pinned)):
            array.flags.writeable = False
            object.__setattr__(self, name, array)
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "extras", {key: np.asarray(value) for key, value in self.extras.items()})

    def __len__(self) -> int:
        return len(self.names)

    @classmethod
    def from_scheme(cls, scheme: str, positions: ArrayLike, **kwargs) -> "Landmarks":
        return cls(scheme, get_scheme(scheme).names, positions, **kwargs)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def subset(self, names) -> "Landmarks":
        """The landmarks called `names`, in that order (LandmarkFitError if any is missing)."""
        missing = [n for n in names if n not in self.names]
        if missing:
            raise LandmarkFitError(f"missing landmarks {', '.join(missing[:5])}"
                                   f"{' ...' if len(missing) > 5 else ''}")
        order = np.array([self.names.index(n) for n in names], dtype=np.int64)
        return Landmarks("custom", tuple(names), self.positions[order], self.vertex_index[order],
                         self.pinned[order], {k: v[order] for k, v in self.extras.items()})

    def to_scheme(self, scheme: str) -> "Landmarks":
        """These landmarks restricted to `scheme` (e.g. iBUG-68 -> facereg48)."""
        target = get_scheme(scheme)
        return replace(self.subset(target.names), scheme=scheme)

    def with_positions(self, positions: ArrayLike, **kwargs) -> "Landmarks":
        return replace(self, positions=positions, **kwargs)

    def transformed(self, matrix: ArrayLike) -> "Landmarks":
        from facereg.geometry import transform_points

        return self.with_positions(transform_points(self.positions, matrix))


#: Largest coordinate accepted in a landmark file (in its own unit, 1 km in mm): beyond it a number
#: is a corrupt file, not a position on a face.
MAX_COORDINATE = 1e6
#: Most landmarks a file may hold.
MAX_LANDMARKS = 100_000


def _check_positions(positions: NDArray, *, path: Path) -> None:
    """Finite, face-plausible coordinates, a sane count: InputFileError naming the first bad one."""
    if len(positions) > MAX_LANDMARKS:
        raise InputFileError(f"{len(positions):,} landmarks is more than {MAX_LANDMARKS:,}; is this a "
                             "landmark file?", path=path)
    bad = ~np.isfinite(positions).all(axis=1)
    if bad.any():
        raise InputFileError(f"landmark {int(np.argmax(bad))} has a NaN or infinite coordinate "
                             f"{positions[np.argmax(bad)].tolist()}; fix or re-pick it", path=path)
    far = np.abs(positions).max(axis=1) > MAX_COORDINATE if len(positions) else np.zeros(0, bool)
    if far.any():
        raise InputFileError(f"landmark {int(np.argmax(far))} is at {positions[np.argmax(far)].tolist()}, "
                             f"beyond {MAX_COORDINATE:g} from the origin; fix or re-pick it", path=path)


def _scheme_of_names(names: tuple[str, ...]) -> str:
    for scheme in SCHEMES.values():
        if names == scheme.names:
            return scheme.name
    return "custom"


def _names_for_unnamed(count: int, *, path: Path) -> tuple[str, tuple[str, ...]]:
    scheme = scheme_for_count(count)
    if scheme is None:
        return "custom", tuple(f"point_{i:02d}" for i in range(count))
    return scheme.name, scheme.names


def _to_mm(points: NDArray, unit: str | None, *, path: Path) -> NDArray:
    if unit is None:
        if len(points) >= 3:
            unit = guess_unit(points)
        if unit is None:
            from facereg.errors import UnitsError

            raise UnitsError("cannot tell the unit of these landmarks from their spread; pass --unit",
                             path=path)
    return points * MM_PER_UNIT[normalize_unit(unit)]


# ---- facereg JSON ---------------------------------------------------------------------------------
def _read_json(path: Path, unit: str | None) -> Landmarks:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputFileError(f"not valid JSON ({exc})", path=path) from None
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        raise InputFileError(f"not a facereg landmark file (no \"format\": \"{FORMAT_NAME}\"); "
                             "use .pp or .ljson for other tools' files", path=path)
    entries = data.get("landmarks")
    if not isinstance(entries, list) or not entries:
        raise InputFileError("no landmarks in the file", path=path)
    try:
        names = tuple(str(e["name"]) for e in entries)
        positions = np.array([e["position"] for e in entries], dtype=np.float64).reshape(len(entries), 3)
    except (KeyError, TypeError, ValueError):
        raise InputFileError("each landmark needs a name and a position [x, y, z]", path=path) from None
    if not all(isinstance(e, dict) and isinstance(e.get("position"), list)
               and all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in e["position"])
               for e in entries):
        raise InputFileError("each landmark needs a name and a position [x, y, z] of three numbers",
                             path=path)
    _check_positions(positions, path=path)
    unit = data.get("unit", "mm")
    try:
        positions = positions * MM_PER_UNIT[normalize_unit(unit)]
    except (KeyError, ValueError, TypeError, AttributeError):
        raise InputFileError(f"unknown \"unit\": {unit!r}; use one of {', '.join(MM_PER_UNIT)}",
                             path=path) from None
    try:
        vertex_index = [int(e["vertex"]) if e.get("vertex") is not None else -1 for e in entries]
        pinned = [bool(e.get("pinned", False)) for e in entries]
    except (TypeError, ValueError, OverflowError):
        raise InputFileError("a landmark's \"vertex\" is not a whole number", path=path) from None
    if any(abs(v) >= 2**62 for v in vertex_index):
        raise InputFileError("a landmark's \"vertex\" is out of range", path=path)
    extras: dict = {}
    reserved = {"name", "position", "vertex", "pinned"}
    for key in sorted({k for e in entries for k in e} - reserved):
        values = [e.get(key) for e in entries]
        if all(isinstance(v, (int, float, bool)) for v in values):
            extras[key] = np.array(values)
    if len(set(names)) < len(names):
        duplicate = next(n for n in names if names.count(n) > 1)
        raise InputFileError(f"landmark name {duplicate!r} appears twice; names must be unique", path=path)
    scheme = data.get("scheme") or _scheme_of_names(names)
    if not isinstance(scheme, str):
        raise InputFileError(f"\"scheme\" is {scheme!r}, not a name", path=path)
    if scheme in SCHEMES and names != SCHEMES[scheme].names:
        scheme = _scheme_of_names(names)     # the names decide: a declared scheme they do not match is wrong
    return Landmarks(scheme, names, positions, vertex_index, pinned, extras)


def _json_value(value):
    if isinstance(value, np.generic):
        return value.item()
    return value


def _write_json(path: Path, landmarks: Landmarks, unit: str) -> None:
    factor = MM_PER_UNIT[unit]
    entries = []
    for i, name in enumerate(landmarks.names):
        entry = {"name": name, "position": [round(float(x) / factor, 6) for x in landmarks.positions[i]]}
        if landmarks.vertex_index[i] >= 0:
            entry["vertex"] = int(landmarks.vertex_index[i])
        if landmarks.pinned[i]:
            entry["pinned"] = True
        for key, values in landmarks.extras.items():
            if values.ndim == 1:
                entry[key] = _json_value(values[i])
        entries.append(entry)
    data = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "scheme": landmarks.scheme,
            "unit": unit, "landmarks": entries}
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


# ---- MeshLab PickedPoints -------------------------------------------------------------------------
def _read_pp(path: Path, unit: str | None) -> Landmarks:
    try:
        root = ET.fromstring(path.read_bytes())
    except (ET.ParseError, LookupError, ValueError) as exc:   # LookupError: unknown encoding declared
        raise InputFileError(f"not a valid MeshLab .pp XML file ({exc})", path=path) from None
    points = root.findall(".//point")
    if root.tag != "PickedPoints" or not points:
        raise InputFileError("no <point> elements in a <PickedPoints> document", path=path)
    try:
        positions = np.array([[float(p.get(a)) for a in "xyz"] for p in points])
    except (TypeError, ValueError):
        raise InputFileError("a <point> lacks a numeric x, y or z attribute", path=path) from None
    _check_positions(positions, path=path)
    active = np.array([p.get("active", "1") != "0" for p in points])
    names = tuple(p.get("name", str(i)) for i, p in enumerate(points))
    if all(n.isdigit() for n in names) or len(set(names)) < len(names):
        order = (np.argsort([int(n) for n in names], kind="stable")
                 if all(n.isascii() and n.isdigit() and len(n) < 10 for n in names) else np.arange(len(names)))
        positions, active = positions[order], active[order]
        scheme, names = _names_for_unnamed(len(names), path=path)
    else:
        scheme = _scheme_of_names(names)
    positions = _to_mm(positions, unit, path=path)
    return Landmarks(scheme, names, positions, extras={"active": active})


def _write_pp(path: Path, landmarks: Landmarks, unit: str, mesh_name: str | None) -> None:
    factor = MM_PER_UNIT[unit]
    root = ET.Element("PickedPoints")
    document = ET.SubElement(root, "DocumentData")
    ET.SubElement(document, "DataFileName", name=mesh_name or "")
    ET.SubElement(document, "templateName", name=landmarks.scheme)
    for name, position in zip(landmarks.names, landmarks.positions / factor):
        ET.SubElement(root, "point", x=f"{position[0]:.6f}", y=f"{position[1]:.6f}",
                      z=f"{position[2]:.6f}", active="1", name=name)
    ET.indent(root)
    atomic_write_text(path, "<!DOCTYPE PickedPoints>\n" + ET.tostring(root, encoding="unicode") + "\n")


# ---- menpo LJSON ----------------------------------------------------------------------------------
# Label names menpo files use for the iBUG groups, in iBUG order. "left" in menpo is image-left,
# i.e. the subject's right: iBUG 17-21 and 36-41.
_LJSON_GROUPS = (
    (("jaw", "chin"), 17), (("left_eyebrow", "leyebrow"), 5), (("right_eyebrow", "reyebrow"), 5),
    (("nose",), 9), (("left_eye", "leye"), 6), (("right_eye", "reye"), 6), (("mouth",), 20),
)


def _ibug_order_from_labels(labels: list, count: int, *, path: Path) -> NDArray[np.int64] | None:
    """Point order that lists menpo label groups in iBUG order, or None for non-iBUG labels."""
    if count != 68 or not labels:
        return None
    masks = {str(item.get("label", "")).lower(): item.get("mask", []) for item in labels}
    order: list[int] = []
    for aliases, size in _LJSON_GROUPS:
        mask = next((masks[a] for a in aliases if a in masks), None)
        if not isinstance(mask, list) or len(mask) != size:
            return None
        if not all(isinstance(i, int) and not isinstance(i, bool) for i in mask):
            raise InputFileError("LJSON label masks must list point numbers", path=path)
        order += mask
    if sorted(order) != list(range(68)):
        raise InputFileError("LJSON label masks do not cover the 68 points exactly once", path=path)
    return np.array(order, dtype=np.int64)


def _read_ljson(path: Path, unit: str | None) -> Landmarks:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputFileError(f"not valid JSON ({exc})", path=path) from None
    try:
        if "groups" in data:   # LJSON v3
            group = next(iter(data["groups"].values()))
            points, labels = group["landmarks"]["points"], group.get("labels", [])
        else:                  # LJSON v1/v2
            points, labels = data["landmarks"]["points"], data.get("labels", [])
        if not all(isinstance(c, (int, float)) and not isinstance(c, bool) or c is None
                   for p in points for c in p):
            raise InputFileError("LJSON points must hold numbers (or null for a missing landmark)",
                                 path=path)
        positions = np.array([[np.nan if c is None else c for c in p] for p in points], dtype=np.float64)
        labels = labels if isinstance(labels, list) and all(isinstance(x, dict) for x in labels) else []
    except (KeyError, TypeError, ValueError, StopIteration, AttributeError, IndexError):
        raise InputFileError("not a menpo LJSON landmark file (no groups/landmarks/points)",
                             path=path) from None
    if positions.ndim != 2 or positions.shape[1] != 3 or not len(positions):
        raise InputFileError(f"expected 3-D points, got an array of shape {positions.shape}", path=path)
    missing = np.array([any(c is None for c in p) for p in points], dtype=bool)
    _check_positions(positions[~missing], path=path)
    order = _ibug_order_from_labels(labels, len(positions), path=path)
    if order is not None:
        positions, missing = positions[order], missing[order]
        scheme, names = "ibug68", IBUG68_NAMES
    else:
        scheme, names = _names_for_unnamed(len(positions), path=path)
    if missing.all():
        raise InputFileError("all landmark positions are null", path=path)
    good = positions[~missing]
    positions = np.where(missing[:, None], 0.0, positions)
    if unit is None:
        unit = guess_unit(good) if len(good) >= 3 else None
    positions = _to_mm(positions, unit, path=path)
    # "missing" (no position at all) is kept apart from "visible" (a position the scan does not show):
    # only the first makes the file unusable on a mesh (read_landmarks_on).
    extras = {"visible": ~missing, "missing": missing} if missing.any() else {}
    return Landmarks(scheme, names, positions, extras=extras)


def _write_ljson(path: Path, landmarks: Landmarks, unit: str) -> None:
    factor = MM_PER_UNIT[unit]
    points = [[round(float(x) / factor, 6) for x in p] for p in landmarks.positions]
    labels = []
    if landmarks.scheme == "ibug68":
        start = 0
        for aliases, size in _LJSON_GROUPS:
            labels.append({"label": aliases[0], "mask": list(range(start, start + size))})
            start += size
    else:
        labels.append({"label": landmarks.scheme, "mask": list(range(len(points)))})
    data = {"version": 3, "groups": {"LJSON": {"landmarks": {"points": points, "connectivity": []},
                                                "labels": labels}}}
    atomic_write_text(path, json.dumps(data, indent=1) + "\n")


# ---- entry points ---------------------------------------------------------------------------------
def read_landmarks(path: Path | str, *, unit: str | None = None) -> Landmarks:
    """Read a landmark file by extension (.json, .pp, .ljson); positions returned in mm.

    Parameters
    ----------
    unit : str, optional
        Unit of the positions in .pp/.ljson files (the unit of the mesh they were picked on);
        guessed from their spread when omitted. facereg JSON states its own unit.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in LANDMARK_SUFFIXES:
        raise InputFileError(f"unsupported landmark format {suffix or '(no extension)'!r}; use one of "
                             f"{', '.join(LANDMARK_SUFFIXES)}", path=path)
    if not path.is_file():
        raise InputFileError("landmark file not found", path=path)
    reader = {".json": _read_json, ".pp": _read_pp, ".ljson": _read_ljson}[suffix]
    try:
        return reader(path, unit)
    except InputFileError as exc:
        exc.path = exc.path or path
        raise


def write_landmarks(path: Path | str, landmarks: Landmarks, *, unit: str = "mm",
                    mesh_name: str | None = None) -> Path:
    """Write landmarks in the format the extension names, atomically.

    `unit` is the unit to write positions in (.pp/.ljson should match their mesh file).
    """
    path = Path(path)
    suffix = path.suffix.lower()
    unit = normalize_unit(unit)
    if suffix == ".json":
        _write_json(path, landmarks, unit)
    elif suffix == ".pp":
        _write_pp(path, landmarks, unit, mesh_name)
    elif suffix == ".ljson":
        _write_ljson(path, landmarks, unit)
    else:
        raise InputFileError(f"cannot write landmarks as {suffix or '(no extension)'!r}; use one of "
                             f"{', '.join(LANDMARK_SUFFIXES)}", path=path)
    return path


def check_landmarks_fit(landmarks: Landmarks, mesh, *, max_median_mm: float = 8.0,
                        max_single_mm: float = 50.0, path: Path | str | None = None) -> NDArray[np.float64]:
    """Distances (k,) mm from each landmark to the mesh surface; LandmarkFitError when they do not fit.

    Landmarks whose median distance to the surface exceeds `max_median_mm` belong to another mesh,
    another frame or another unit; a single landmark farther than `max_single_mm` (5 cm: off the
    face, whatever the holes of the scan) is a mistake in the file. Positions must be finite.
    """
    positions = landmarks.positions
    if not len(positions) or not np.isfinite(positions).all():
        raise LandmarkFitError("landmark positions are missing or not finite; fix or re-pick them", path=path)
    distance = mesh.closest_points(positions).distance_mm
    median = float(np.median(distance))
    if median > max_median_mm:
        raise LandmarkFitError(
            f"landmarks are {median:.1f} mm (median) from the surface of {Path(mesh.name).name or 'the mesh'}: "
            "they belong to another mesh, frame or unit (check --unit)", path=path)
    worst = int(np.argmax(distance))
    if distance[worst] > max_single_mm:
        raise LandmarkFitError(
            f"landmark {landmarks.names[worst]!r} is {distance[worst]:.0f} mm from the surface (the others: "
            f"{median:.1f} mm median); move it onto the face (facereg correct) or fix the file", path=path)
    return distance


def read_landmarks_on(path: Path | str, mesh) -> Landmarks:
    """The landmarks in `path` for `mesh`: read in the mesh's source unit, then checked to lie on its
    surface (:func:`check_landmarks_fit`; LandmarkFitError naming `path` when they do not)."""
    landmarks = read_landmarks(path, unit=mesh.source_unit)
    missing = np.flatnonzero(np.asarray(landmarks.extras.get("missing", ()), dtype=bool))
    if len(missing):
        raise LandmarkFitError(
            f"{len(missing)} landmarks have no position (null in the file; first: "
            f"{landmarks.names[missing[0]]!r}); place them with facereg correct", path=path)
    check_landmarks_fit(landmarks, mesh, path=path)
    return landmarks
