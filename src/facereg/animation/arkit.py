"""Apple ARKit's 52 blendshape names, their ICT-FaceKit shapes, and ARKit takes (Live Link Face CSV, JSON).

Names. :data:`ARKIT_NAMES` are the 52 ``ARFaceAnchor.BlendShapeLocation`` names in Apple's order
(the order of Epic's Live Link Face CSV columns and of its network packets), spelled as the Swift
constants (``eyeBlinkLeft``, ``jawOpen``, ...): the morph-target names avatar tools (three.js
loaders, Ready Player Me, VRM/Blender add-ons) expect. "Left" is the subject's left. ICT-FaceKit
names its shapes after ARKit's raw values (``eyeBlink_L``; +x is the subject's left), so the map is
one to one except: ``browInnerUp`` and ``cheekPuff`` are split in ICT into ``_L``/``_R`` halves (the
ARKit shape is their sum), ICT has no ``tongueOut``, and ICT's ``cheekRaiser_L/_R`` (not in its
config) have no ARKit name.

Takes. :func:`read_take` reads

* a Live Link Face CSV: a header row ``Timecode,BlendShapeCount,EyeBlinkLeft,...`` (the 52 names
  capitalised, Apple's order), then one row per captured frame; ``Timecode`` is SMPTE
  ``HH:MM:SS:FF.fff`` (frames at the take's rate, given or estimated from the row count) or plain
  seconds; the optional ``HeadYaw, HeadPitch, HeadRoll, LeftEyeYaw, ... RightEyeRoll`` columns are
  radians (Live Link's convention) and are kept as rotations;
* a JSON list of frames ``[{"t": seconds, "weights": {name: w, ...}}, ...]`` (names as in ARKit,
  either spelling, or ICT's), optionally with ``"head": [yaw, pitch, roll]`` in radians.

Column and key names match case-insensitively, in either ARKit spelling (``EyeBlinkLeft``,
``eyeBlink_L``). :func:`resample_take` resamples a take to a fixed frame rate (linear).
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from facereg.errors import InputFileError

#: ARKit's 52 blendshape names in Apple's order (ARFaceAnchor.BlendShapeLocation, Live Link Face).
ARKIT_NAMES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft", "eyeSquintLeft",
    "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight", "jawForward", "jawLeft", "jawRight", "jawOpen", "mouthClose",
    "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight", "mouthSmileLeft", "mouthSmileRight",
    "mouthFrownLeft", "mouthFrownRight", "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft",
    "mouthStretchRight", "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft", "noseSneerRight", "tongueOut",
)
#: ARKit names ICT-FaceKit has no shape for.
ARKIT_ABSENT_IN_ICT: tuple[str, ...] = ("tongueOut",)
#: Live Link Face's rotation columns (radians), in its order.
ROTATION_COLUMNS: tuple[str, ...] = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch",
                                     "LeftEyeRoll", "RightEyeYaw", "RightEyePitch", "RightEyeRoll")


def ict_name(arkit: str) -> str:
    """ICT-FaceKit / ARKit raw-value spelling of an ARKit name: ``eyeBlinkLeft`` -> ``eyeBlink_L``."""
    for side, suffix in (("Left", "_L"), ("Right", "_R")):
        # jawLeft, mouthLeft: the side is the motion, not a half of the face
        if arkit.endswith(side) and arkit not in ("jawLeft", "jawRight", "mouthLeft", "mouthRight"):
            return arkit[:-len(side)] + suffix
    return arkit


#: ARKit name -> the ICT shapes whose sum it is (empty for tongueOut).
ARKIT_FROM_ICT: Mapping[str, tuple[str, ...]] = MappingProxyType({
    name: (() if name in ARKIT_ABSENT_IN_ICT else
           (f"{name}_L", f"{name}_R") if name in ("browInnerUp", "cheekPuff") else (ict_name(name),))
    for name in ARKIT_NAMES})


def _key(name: str) -> str:
    return re.sub(r"[^a-z0-9]", "", name.lower())


def _lookup() -> dict[str, str]:
    """Normalised spelling -> ARKit name, for both spellings (``eyeblinkleft``, ``eyeblinkl``)."""
    table = {_key(n): n for n in ARKIT_NAMES}
    table.update({_key(ict_name(n)): n for n in ARKIT_NAMES})
    return table


_ARKIT_LOOKUP = _lookup()


def canonical_name(name: str, vocabulary: Sequence[str] = ARKIT_NAMES) -> str | None:
    """The entry of `vocabulary` that `name` spells (case, ``_L``/``Left`` and separators ignored), or None."""
    key = _key(name)
    table = {_key(v): v for v in vocabulary}
    if key in table:
        return table[key]
    arkit = _ARKIT_LOOKUP.get(key)
    if arkit is None:
        return None
    for candidate in (arkit, ict_name(arkit)):
        if candidate in vocabulary:
            return candidate
    return None


# ----- takes -------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Take:
    """Blendshape weights over time (ARKit names) with optional head and eye rotations.

    Attributes
    ----------
    times_s : (f,) float64
        Strictly increasing, starting at 0.
    names : tuple of str
        The weight columns present, ARKit names.
    weights : (f, k) float64
        Weights per frame and name (ARKit range [0, 1]; not clipped).
    rotations : dict of str to (f,) float64
        Radians per :data:`ROTATION_COLUMNS` entry present (``HeadYaw``, ...).
    source : str
    """

    times_s: NDArray[np.float64]
    names: tuple[str, ...]
    weights: NDArray[np.float64]
    rotations: Mapping[str, NDArray[np.float64]]
    source: str = ""

    @property
    def frame_count(self) -> int:
        return len(self.times_s)

    @property
    def duration_s(self) -> float:
        return float(self.times_s[-1]) if len(self.times_s) else 0.0

    def weights_for(self, names: Sequence[str]) -> NDArray[np.float64]:
        """(f, len(names)) weights in the order of `names` (a rig's targets; either spelling); 0 for absent ones."""
        out = np.zeros((self.frame_count, len(names)))
        index = {n: i for i, n in enumerate(self.names)}
        for j, name in enumerate(names):
            arkit = canonical_name(name)
            if arkit is None and name[-2:] in ("_L", "_R") and name[:-2] in ("browInnerUp", "cheekPuff"):
                arkit = name[:-2]   # an ICT half of a split ARKit shape takes the ARKit weight
            if arkit is not None and arkit in index:
                out[:, j] = self.weights[:, index[arkit]]
        return out


_SMPTE = re.compile(r"^\s*(\d+):(\d+):(\d+)[:;.](\d+(?:\.\d+)?)\s*$")


def _timecodes(values: list[str], *, fps: float | None, path: Path) -> NDArray[np.float64]:
    """Seconds from Live Link timecodes ``HH:MM:SS:FF.fff`` (frames at `fps`) or plain seconds."""
    parsed = []
    smpte = bool(values) and all(_SMPTE.match(v) for v in values)
    for row, value in enumerate(values):
        if smpte:
            h, m, s, f = _SMPTE.match(value).groups()
            parsed.append((int(h) * 3600 + int(m) * 60 + int(s), float(f)))
        else:
            try:
                parsed.append((float(value), 0.0))
            except ValueError:
                raise InputFileError(f"row {row + 2}: timecode {value!r} is neither HH:MM:SS:FF.fff nor seconds; "
                                     "export the take again from Live Link Face", path=path) from None
    seconds = np.array([p[0] for p in parsed], dtype=np.float64)
    frames = np.array([p[1] for p in parsed], dtype=np.float64)
    if smpte:
        if fps is None:
            # The frame field counts at the capture rate: the largest frame number + 1 bounds it; the
            # usual rates are 24, 25, 30, 50 and 60.
            top = float(frames.max()) + 1 if len(frames) else 30.0
            fps = next((r for r in (24.0, 25.0, 30.0, 50.0, 60.0) if top <= r + 1e-6), math.ceil(top))
        seconds = seconds + frames / fps
    if len(seconds) and not np.all(np.isfinite(seconds)):
        raise InputFileError("a timecode is not finite", path=path)
    return seconds


def _finish(times: NDArray, names: list[str], weights: NDArray, rotations: dict, *, path: Path) -> Take:
    if len(times) == 0:
        raise InputFileError("the take has no frames", path=path)
    order = np.argsort(times, kind="stable")
    times, weights = times[order], weights[order]
    rotations = {k: v[order] for k, v in rotations.items()}
    keep = np.concatenate([[True], np.diff(times) > 1e-9])   # repeated timecodes: keep the first
    if not np.all(np.isfinite(weights)):
        bad = int(np.flatnonzero(~np.isfinite(weights).all(axis=1))[0])
        raise InputFileError(f"frame {bad}: a weight is not a finite number", path=path)
    times = times[keep] - times[keep][0]
    return Take(times, tuple(names), weights[keep], {k: v[keep] for k, v in rotations.items()}, str(path))


def parse_live_link_csv(text: str, *, path: Path | str = "take.csv", fps: float | None = None) -> Take:
    """A Live Link Face CSV take (see the module docstring) from its text.

    Parameters
    ----------
    text : str
        The file's contents.
    path : path-like
        Named in error messages.
    fps : float, optional
        Capture rate the SMPTE frame field counts in; estimated from the frame numbers if None.

    Raises
    ------
    InputFileError
        No header, no ARKit column, a row of the wrong length, a value that is not a number.
    """
    path = Path(path)
    rows = [row for row in csv.reader(io.StringIO(text.lstrip("\ufeff"))) if any(cell.strip() for cell in row)]
    if not rows:
        raise InputFileError("empty file; expected a Live Link Face CSV (Timecode,BlendShapeCount,EyeBlinkLeft,...)",
                             path=path)
    header = [cell.strip() for cell in rows[0]]
    lowered = [_key(h) for h in header]
    if "timecode" not in lowered:
        raise InputFileError("no Timecode column in the first row; expected a Live Link Face CSV "
                             "(Timecode,BlendShapeCount,EyeBlinkLeft,...)", path=path)
    time_column = lowered.index("timecode")
    weight_columns: dict[str, int] = {}
    rotation_columns: dict[str, int] = {}
    rotation_keys = {_key(r): r for r in ROTATION_COLUMNS}
    for column, cell in enumerate(header):
        if column == time_column or _key(cell) == "blendshapecount":
            continue
        if _key(cell) in rotation_keys:
            rotation_columns[rotation_keys[_key(cell)]] = column
            continue
        arkit = _ARKIT_LOOKUP.get(_key(cell))
        if arkit is not None and arkit not in weight_columns:
            weight_columns[arkit] = column
    if not weight_columns:
        raise InputFileError("no ARKit blendshape column (EyeBlinkLeft, JawOpen, ...) in the header", path=path)
    names = [n for n in ARKIT_NAMES if n in weight_columns]
    body = rows[1:]
    if not body:
        raise InputFileError("the take has a header but no frames", path=path)
    for number, row in enumerate(body, start=2):
        if len(row) < len(header):
            raise InputFileError(f"row {number} has {len(row)} values for {len(header)} columns; the file is "
                                 "truncated or not comma-separated", path=path)
    try:
        values = np.array([[float(row[weight_columns[n]]) for n in names] for row in body], dtype=np.float64)
        rotations = {name: np.array([float(row[c]) for row in body], dtype=np.float64)
                     for name, c in rotation_columns.items()}
    except ValueError as exc:
        raise InputFileError(f"a blendshape value is not a number ({exc}); expected decimals like 0.25",
                             path=path) from None
    times = _timecodes([row[time_column].strip() for row in body], fps=fps, path=path)
    return _finish(times, names, values, rotations, path=path)


def parse_frames_json(document, *, path: Path | str = "take.json") -> Take:
    """A take from a JSON list of frames ``[{"t": s, "weights": {name: w}, "head": [y, p, r]?}, ...]``."""
    path = Path(path)
    frames = document.get("frames") if isinstance(document, dict) else document
    if not isinstance(frames, list) or not frames:
        raise InputFileError('expected a JSON list of frames [{"t": seconds, "weights": {name: weight}}, ...]',
                             path=path)
    names: list[str] = []
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict) or not isinstance(frame.get("weights"), dict) or "t" not in frame:
            raise InputFileError(f'frame {i} is not {{"t": seconds, "weights": {{name: weight}}}}', path=path)
        for key in frame["weights"]:
            arkit = _ARKIT_LOOKUP.get(_key(str(key)))
            if arkit is None:
                raise InputFileError(f"frame {i}: unknown blendshape {key!r}; use ARKit names (eyeBlinkLeft, "
                                     "jawOpen, ...)", path=path)
            if arkit not in names:
                names.append(arkit)
    names = [n for n in ARKIT_NAMES if n in names]
    column = {n: j for j, n in enumerate(names)}
    weights = np.zeros((len(frames), len(names)))
    times = np.empty(len(frames))
    heads = []
    try:
        for i, frame in enumerate(frames):
            times[i] = float(frame["t"])
            for key, value in frame["weights"].items():
                weights[i, column[_ARKIT_LOOKUP[_key(str(key))]]] = float(value)
            if "head" in frame:
                head = [float(v) for v in frame["head"]]
                if len(head) != 3:
                    raise ValueError("head must be [yaw, pitch, roll]")
                heads.append(head)
    except (TypeError, ValueError) as exc:
        raise InputFileError(f"frame {i}: {exc}; times and weights must be numbers", path=path) from None
    if not np.all(np.isfinite(times)):
        raise InputFileError("a frame time is not finite", path=path)
    rotations = {}
    if heads and len(heads) == len(frames):
        head = np.array(heads)
        rotations = {"HeadYaw": head[:, 0], "HeadPitch": head[:, 1], "HeadRoll": head[:, 2]}
    return _finish(times, names, weights, rotations, path=path)


def read_take(path: str | os.PathLike, *, fps: float | None = None) -> Take:
    """A take from a Live Link Face ``.csv`` or a frames ``.json`` file (see the module docstring).

    Raises
    ------
    InputFileError
        Missing or unreadable file, another extension, or contents that are not a take.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".json"):
        raise InputFileError(f"unsupported take {path.suffix or '(no extension)'!r}; give a Live Link Face "
                             ".csv or a .json list of frames", path=path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputFileError("file not found", path=path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"cannot read the take ({exc.__class__.__name__}); is it a text file?",
                             path=path) from None
    if suffix == ".csv":
        return parse_live_link_csv(text, path=path, fps=fps)
    try:
        document = json.loads(text)
    except json.JSONDecodeError as exc:
        raise InputFileError(f"not valid JSON ({exc.msg}, line {exc.lineno})", path=path) from None
    return parse_frames_json(document, path=path)


def resample_take(take: Take, fps: float) -> Take:
    """The take sampled at `fps` from 0 to its last time (linear between its frames; angles too)."""
    if not (fps > 0 and math.isfinite(fps)):
        raise ValueError(f"fps must be positive, got {fps}")
    count = int(math.floor(take.duration_s * fps + 1e-9)) + 1
    times = np.arange(count) / fps
    weights = np.column_stack([np.interp(times, take.times_s, take.weights[:, j])
                               for j in range(take.weights.shape[1])]) if take.weights.shape[1] else \
        np.zeros((count, 0))
    rotations = {k: np.interp(times, take.times_s, v) for k, v in take.rotations.items()}
    return Take(times, take.names, weights, rotations, take.source)


__all__ = ["ARKIT_ABSENT_IN_ICT", "ARKIT_FROM_ICT", "ARKIT_NAMES", "ROTATION_COLUMNS", "Take", "canonical_name",
           "ict_name", "parse_frames_json", "parse_live_link_csv", "read_take", "resample_take"]
