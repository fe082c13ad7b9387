"""ASCII MPEG-4 FAP streams (.fap) and the Xface FDP file (.fdp).

The .fap layout (``../shared/docs/mpeg4-facial-animation.md`` section 6)::

    # optional comment lines
    <version> <name> <fps> <frame count>          e.g. "2.1 joy.fap 25 108"
    <mask: 68 flags 0/1, one per FAP 1..68>
    <frame number> <values of the FAPs whose flag is 1, in FAP order>
    ...                                            two lines per frame

Quirks of real files that :func:`parse_fap_text` accepts:

* version "2.0" (VREng) or "2.1" (Xface, Greta); kept as text, the values are read the same way;
* a name with spaces (Greta "AU Interpolation_1131.fap") or a Windows path (Xface): the name is
  everything between the first token and the last two;
* Greta's 69 mask flags (its FAP count includes a null FAP 0 at the end): the 69th flag is ignored;
* comment lines starting with ``#``, blank lines, tabs, trailing spaces, CRLF or CR line ends, a UTF-8 BOM;
* frame numbers starting at 1 or any other number: they are kept, never used as an index;
* FAP 1 (viseme) as 4 numbers (select1 select2 blend def, Xface) or 1 (Greta: the viseme id);
  FAP 2 (expression) as 6 numbers (select1 intensity1 select2 intensity2 init_face def) or 1;
  the count of values on the line tells which.

A masked-off FAP is NaN in :attr:`FapStream.values`; :meth:`FapStream.low_level` gives 0 for it (as
Xface plays it) or the last sent value.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from itertools import product
from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg._validate import frozen_copy
from facereg.errors import InputFileError
from facereg.io.atomic import atomic_write_text

FAP_COUNT = 68
#: Numbers FAP 1 and FAP 2 take on a value line: the standard layout first, then Greta's single value.
VISEME_FIELDS = ("select1", "select2", "blend", "viseme_def")
EXPRESSION_FIELDS = ("select1", "intensity1", "select2", "intensity2", "init_face", "expression_def")
_HIGH_LEVEL_COUNTS = {0: (4, 1), 1: (6, 1)}
#: Plausibility bounds of the reader: beyond them a number is a corrupt file, not an animation.
MAX_FRAME_RATE = 1000.0
MAX_FAP_VALUE = 1e7      # FAPU; a full turn is 628,319 angle units (1e-5 rad)
_VERSION = re.compile(r"\d+(\.\d+)*")


@dataclass(frozen=True, eq=False)
class FapStream:
    """A stream of FAP frames (what a .fap file holds). Arrays are read-only.

    Attributes
    ----------
    values : (frames, 68) float
        FAP values in FAPU (angle FAPs in 1e-5 rad), column i = FAP i + 1; NaN where the mask is off.
        Columns 0 and 1 (FAPs 1, 2) hold viseme_select1 and expression_select1; the full high-level
        fields are in `viseme` and `expression`.
    frame_rate : float
        Frames per second.
    mask : (frames, 68) bool
        Whether each FAP was sent in each frame. Default: where `values` is finite (FAPs 1 and 2:
        where `viseme` / `expression` rows are given).
    name, version : str
        Header fields ("2.1" unless read otherwise; the version is informational).
    frame_numbers : (frames,) int
        As written in the file (may start at 1); default 0, 1, 2, ...
    viseme : (frames, 4) float
        FAP 1 fields select1 (0-14), select2, blend (0-63), viseme_def; NaN rows where FAP 1 is off.
        A Greta one-number FAP 1 is read as (id, 0, 63, 0): that viseme alone.
    expression : (frames, 6) float
        FAP 2 fields select1 (0-6), intensity1 (0-63), select2, intensity2, init_face, expression_def;
        a one-number FAP 2 is read as (id, 63, 0, 0, 0, 0).
    """

    values: NDArray[np.float64]
    frame_rate: float
    mask: NDArray[np.bool_] | None = None
    name: str = ""
    version: str = "2.1"
    frame_numbers: NDArray[np.int64] | None = None
    viseme: NDArray[np.float64] | None = None
    expression: NDArray[np.float64] | None = None

    def __post_init__(self):
        values = np.array(self.values, dtype=np.float64)
        if values.ndim != 2 or values.shape[1] != FAP_COUNT:
            raise ValueError(f"values must have shape (frames, 68), got {values.shape}")
        frames = len(values)
        if not (np.isfinite(self.frame_rate) and self.frame_rate > 0):
            raise ValueError(f"frame_rate must be positive, got {self.frame_rate}")
        high = {}
        for field, width in (("viseme", 4), ("expression", 6)):
            array = getattr(self, field)
            array = (np.full((frames, width), np.nan) if array is None
                     else np.array(array, dtype=np.float64))
            if array.shape != (frames, width):
                raise ValueError(f"{field} must have shape ({frames}, {width}), got {array.shape}")
            high[field] = array
        if self.mask is None:
            mask = np.isfinite(values)
            mask[:, 0] = np.isfinite(high["viseme"]).all(axis=1)
            mask[:, 1] = np.isfinite(high["expression"]).all(axis=1)
        else:
            mask = np.array(self.mask, dtype=bool)
            if mask.shape != values.shape:
                raise ValueError(f"mask must have shape {values.shape}, got {mask.shape}")
        for column, field in enumerate(("viseme", "expression")):
            on = mask[:, column]
            if not np.isfinite(high[field][on]).all():
                raise ValueError(f"FAP {column + 1} is on in the mask but {field} has NaN in those frames")
            high[field][~on] = np.nan
            values[:, column] = high[field][:, 0]
        values[~mask] = np.nan
        if not np.isfinite(values[mask]).all():
            raise ValueError("values must be finite where the mask is on")
        numbers = (np.arange(frames) if self.frame_numbers is None
                   else np.asarray(self.frame_numbers))
        if numbers.shape != (frames,):
            raise ValueError(f"frame_numbers must have shape ({frames},), got {numbers.shape}")
        if "\n" in self.name or "\r" in self.name:
            raise ValueError("name must be one line")
        object.__setattr__(self, "frame_rate", float(self.frame_rate))
        object.__setattr__(self, "values", frozen_copy(values, np.float64))
        object.__setattr__(self, "mask", frozen_copy(mask, bool))
        object.__setattr__(self, "frame_numbers", frozen_copy(numbers, np.int64))
        object.__setattr__(self, "viseme", frozen_copy(high["viseme"], np.float64))
        object.__setattr__(self, "expression", frozen_copy(high["expression"], np.float64))

    @property
    def frame_count(self) -> int:
        return len(self.values)

    @property
    def duration_s(self) -> float:
        return self.frame_count / self.frame_rate

    @property
    def times_s(self) -> NDArray[np.float64]:
        """(frames,) time of each frame, from its position in the stream (not its frame number)."""
        return np.arange(self.frame_count) / self.frame_rate

    def low_level(self, *, hold: bool = False) -> NDArray[np.float64]:
        """(frames, 68) FAP values with no NaN: FAPs 1 and 2 set to 0, masked-off FAPs 0 (as Xface
        plays them) or, with `hold`, the last value sent (0 before the first)."""
        amplitudes = np.array(self.values)
        amplitudes[:, :2] = np.nan
        if hold:
            rows = np.where(np.isfinite(amplitudes), np.arange(self.frame_count)[:, None], -1)
            last = np.maximum.accumulate(rows, axis=0)
            held = amplitudes[np.maximum(last, 0), np.arange(FAP_COUNT)]
            amplitudes = np.where(last >= 0, held, np.nan)
        return np.nan_to_num(amplitudes, nan=0.0)


def fap_stream_from_amplitudes(fap_amplitudes: ArrayLike, *, frame_rate: float, name: str = "facereg",
                               only_nonzero: bool = True) -> FapStream:
    """A stream of low-level FAPs from (frames, 68) values; FAPs 1 and 2 off.

    With `only_nonzero` the mask is on only where a value is non-zero (as Xface writes), else on for
    every finite value.
    """
    values = np.array(fap_amplitudes, dtype=np.float64)
    if values.ndim != 2 or values.shape[1] != FAP_COUNT:
        raise ValueError(f"fap_amplitudes must have shape (frames, 68), got {values.shape}")
    mask = np.isfinite(values) & ((values != 0) if only_nonzero else True)
    mask[:, :2] = False
    return FapStream(values=values, frame_rate=frame_rate, mask=mask, name=name)


# --- reading ---------------------------------------------------------------------------------------------
class _Lines:
    """Content lines with their 1-based line numbers; blank and '#' comment lines skipped."""

    def __init__(self, text: str):
        self.items = [(number, line.strip()) for number, line in enumerate(text.splitlines(), start=1)
                      if line.strip() and not line.lstrip().startswith("#")]


def _number(token: str) -> float | None:
    try:
        return float(token)
    except ValueError:
        return None


def _parse_header(number: int, line: str, fail) -> tuple[str, str, float, int]:
    tokens = line.split()
    if len(tokens) < 3:
        fail(number, f"expected a header '<version> <name> <fps> <frame count>', got {line!r}")
    version, fps_token, count_token = tokens[0], tokens[-2], tokens[-1]
    if not _VERSION.fullmatch(version):
        fail(number, f"version {version!r} is not a number like 2.1 (is the header line missing?)")
    fps = _number(fps_token)
    if fps is None or not np.isfinite(fps) or fps <= 0:
        fail(number, f"frame rate {fps_token!r} is not a positive number")
    if fps > MAX_FRAME_RATE:
        fail(number, f"frame rate {fps_token!r} is more than {MAX_FRAME_RATE:g} frames per second (corrupt file?)")
    if not (count_token.isascii() and count_token.isdigit() and len(count_token) < 10):
        fail(number, f"frame count {count_token!r} is not a whole number >= 0")
    # The name is the text between the first and the last two tokens, inner spaces kept (Greta).
    name = line[len(version):].strip()
    name = name[:name.rfind(count_token)].rstrip()
    name = name[:name.rfind(fps_token)].rstrip()
    return version, name, fps, int(count_token)


def _parse_mask(number: int, line: str, fail) -> NDArray[np.bool_]:
    tokens = line.split()
    if len(tokens) not in (FAP_COUNT, FAP_COUNT + 1):     # 69: Greta's trailing dummy flag
        fail(number, f"expected {FAP_COUNT} mask flags, got {len(tokens)}")
    for index, token in enumerate(tokens[:FAP_COUNT]):
        if token not in ("0", "1"):
            fail(number, f"mask flag {index + 1} is {token!r}; expected 0 or 1")
    return np.array([token == "1" for token in tokens[:FAP_COUNT]])


def _value_layouts(mask: NDArray[np.bool_]) -> dict[int, tuple[int, int]]:
    """Possible value counts -> (numbers of FAP 1, numbers of FAP 2)."""
    low = int(mask[2:].sum())
    options = [_HIGH_LEVEL_COUNTS[i] if mask[i] else (0,) for i in (0, 1)]
    return {low + a + b: (a, b) for a, b in product(*options)}


def _parse_values(number: int, line: str, mask: NDArray[np.bool_], mask_line: int, fail):
    tokens = line.split()
    frame_token, tokens = tokens[0], tokens[1:]
    try:
        frame_number = int(frame_token)
    except ValueError:
        fail(number, f"frame number {frame_token!r} is not a whole number")
    if abs(frame_number) >= 2**31:
        fail(number, f"frame number {frame_token!r} is out of range (corrupt file?)")
    layouts = _value_layouts(mask)
    if len(tokens) not in layouts:
        expected = " or ".join(str(count) for count in sorted(layouts))
        fail(number, f"expected {expected} values after the frame number for the {int(mask.sum())} FAPs "
                     f"on in the mask of line {mask_line}, got {len(tokens)}")
    n_viseme, n_expression = layouts[len(tokens)]
    owners = ([1] * n_viseme + [2] * n_expression
              + [fap for fap in range(3, FAP_COUNT + 1) if mask[fap - 1]])
    numbers = []
    for token, fap in zip(tokens, owners):
        value = _number(token)
        if value is None:
            fail(number, f"value {token!r} of FAP {fap} is not a number")
        if not np.isfinite(value):
            fail(number, f"value {token!r} of FAP {fap} is not finite")
        if abs(value) > MAX_FAP_VALUE:
            fail(number, f"value {token!r} of FAP {fap} is beyond +-{MAX_FAP_VALUE:g} FAPU (corrupt file?)")
        numbers.append(value)
    viseme = np.full(4, np.nan)
    expression = np.full(6, np.nan)
    if n_viseme:
        viseme[:] = numbers[:4] if n_viseme == 4 else (numbers[0], 0, 63, 0)
        _check_high_level(number, viseme, "viseme", fail)
    if n_expression:
        chunk = numbers[n_viseme:n_viseme + n_expression]
        expression[:] = chunk if n_expression == 6 else (chunk[0], 63, 0, 0, 0, 0)
        _check_high_level(number, expression, "expression", fail)
    values = np.full(FAP_COUNT, np.nan)
    values[mask] = [viseme[0]] * bool(n_viseme) + [expression[0]] * bool(n_expression) \
        + numbers[n_viseme + n_expression:]
    return frame_number, values, viseme, expression


def _check_high_level(number: int, fields: NDArray, what: str, fail) -> None:
    top = 14 if what == "viseme" else 6
    selects = fields[[0, 1]] if what == "viseme" else fields[[0, 2]]
    weights = fields[[2]] if what == "viseme" else fields[[1, 3]]
    if not (np.all(selects == np.round(selects)) and np.all((selects >= 0) & (selects <= top))):
        fail(number, f"{what} select {selects.tolist()} must be whole numbers 0..{top}")
    label = "blend" if what == "viseme" else "intensity"
    if not np.all((weights >= 0) & (weights <= 63)):
        fail(number, f"{what} {label} {weights.tolist()} must be in 0..63")


def parse_fap_text(text: str, *, source: str | Path = "<string>",
                   check_frame_count: bool = True) -> FapStream:
    """Parse the text of an ASCII .fap file (every quirk listed in the module docstring).

    Parameters
    ----------
    text : str
        The file's content (any line ends).
    source : str or Path
        Name used in error messages (the path when reading a file).
    check_frame_count : bool
        Require the number of frames to match the header's frame count (true in every sample file);
        off, a truncated file is read as far as its last complete frame pair.

    Raises
    ------
    InputFileError
        Malformed file; the message names the line number and what is wrong,
        e.g. ``line 7: expected 68 mask flags, got 12``.
    """
    def fail(number: int, message: str):
        raise InputFileError(f"line {number}: {message}", path=source)

    lines = _Lines(text.lstrip("\ufeff")).items
    if not lines:
        raise InputFileError("empty FAP file: expected a header line '<version> <name> <fps> <frame count>'",
                             path=source)
    header_line, header = lines[0]
    version, name, fps, declared = _parse_header(header_line, header, fail)
    body = lines[1:]
    if len(body) % 2 and not check_frame_count:
        body = body[:-1]
    elif len(body) % 2:
        number, _ = body[-1]
        fail(number, "mask line has no value line after it (the file ends)")
    frame_numbers, rows, visemes, expressions, masks = [], [], [], [], []
    for (mask_line, mask_text), (value_line, value_text) in zip(body[::2], body[1::2]):
        mask = _parse_mask(mask_line, mask_text, fail)
        frame_number, values, viseme, expression = _parse_values(value_line, value_text, mask, mask_line, fail)
        masks.append(mask)
        frame_numbers.append(frame_number)
        rows.append(values)
        visemes.append(viseme)
        expressions.append(expression)
    if check_frame_count and len(rows) != declared:
        fail(header_line, f"header says {declared} frames but the file has {len(rows)}")
    frames = len(rows)
    return FapStream(values=np.reshape(rows, (frames, FAP_COUNT)), frame_rate=fps,
                     mask=np.reshape(masks, (frames, FAP_COUNT)), name=name, version=version,
                     frame_numbers=np.asarray(frame_numbers, dtype=np.int64),
                     viseme=np.reshape(visemes, (frames, 4)), expression=np.reshape(expressions, (frames, 6)))


def _read_text(path: Path) -> str:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputFileError(f"cannot read: {exc.strerror or exc}", path=path) from None
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")   # Windows-made headers (cp1252 paths); the numbers are ASCII


def read_fap(path: Path | str, *, check_frame_count: bool = True) -> FapStream:
    """Read an ASCII MPEG-4 .fap file (see :func:`parse_fap_text`)."""
    path = Path(path)
    return parse_fap_text(_read_text(path), source=path, check_frame_count=check_frame_count)


# --- writing ---------------------------------------------------------------------------------------------
def _format_number(value: float) -> str:
    value = float(value)
    return str(int(value)) if value.is_integer() else repr(value)


def format_fap(stream: FapStream) -> str:
    """The .fap text of `stream`: 68 mask flags, FAP 1 as 4 numbers and FAP 2 as 6 (the Xface layout).

    Whitespace in the name becomes "_", so that whitespace-splitting readers (Xface) can read it.
    """
    name = "_".join(stream.name.split()) or "facereg"
    lines = [f"{stream.version} {name} {_format_number(stream.frame_rate)} {stream.frame_count}"]
    for frame in range(stream.frame_count):
        mask = stream.mask[frame]
        lines.append(" ".join("1" if on else "0" for on in mask))
        numbers = [str(int(stream.frame_numbers[frame]))]
        if mask[0]:
            numbers += [_format_number(v) for v in stream.viseme[frame]]
        if mask[1]:
            numbers += [_format_number(v) for v in stream.expression[frame]]
        numbers += [_format_number(v) for v in stream.values[frame, 2:][mask[2:]]]
        lines.append(" ".join(numbers))
    return "\n".join(lines) + "\n"


def write_fap(path: Path | str, stream: FapStream) -> None:
    """Write `stream` as an ASCII .fap file, atomically (temporary file beside it, then rename)."""
    atomic_write_text(path, format_fap(stream))


# --- Xface .fdp ------------------------------------------------------------------------------------------
class FdpInfluence(NamedTuple):
    fap: int          # FAP number 1..68 (the file stores 0-based ids; converted here)
    type: str         # "RaisedCosInfluenceSph", "...WaveX/Y/Z"
    weight: float


class FdpItem(NamedTuple):
    name: str                             # feature point id, e.g. "2.1"
    affects: str                          # submesh name
    index: int                            # control (pivot) vertex
    indices: NDArray[np.int64]            # influence-region vertices
    influences: tuple[FdpInfluence, ...]


class FdpEntity(NamedTuple):
    alias: str                            # "Rest", "aah", "Anger", ...
    category: str                         # "Expression", "Viseme", "Modifier"
    mesh_files: tuple[str, ...]
    binds: tuple[dict[str, str], ...]     # <bind> attributes (submesh, item, pivots)


class FdpFile(NamedTuple):
    """An Xface FDP definition (XML): FAPU, global pose, morph-target entities, feature point regions."""

    version: str
    fapu: dict[str, float]                # ES0, IRISD0, ENS0, MNS0, MW0 in model units
    translation: NDArray[np.float64]      # (3,)
    rotation_axis_angle: NDArray[np.float64]   # (4,) axis x, y, z, angle (rad)
    entities: tuple[FdpEntity, ...]
    items: tuple[FdpItem, ...]


def read_fdp(path: Path | str) -> FdpFile:
    """Read an Xface .fdp file (e.g. ``xface/alice.fdp``). FAP ids are converted to 1-based numbers."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputFileError(f"cannot read: {exc.strerror or exc}", path=path) from None
    try:
        root = ET.fromstring(data)
    except (ET.ParseError, LookupError, ValueError) as exc:   # LookupError: unknown encoding declared
        line = exc.position[0] if getattr(exc, "position", None) else "?"
        raise InputFileError(f"line {line}: not valid FDP XML ({exc})", path=path) from None
    if root.tag != "xfdp":
        raise InputFileError(f"root element is <{root.tag}>, expected <xfdp> (an Xface FDP file)", path=path)

    def floats(element, names) -> NDArray[np.float64]:
        if element is None:
            return np.zeros(len(names))
        try:
            values = np.array([float(element.get(name, 0.0)) for name in names])
        except ValueError:
            raise InputFileError(f"<{element.tag}> has a non-numeric attribute", path=path) from None
        if not np.isfinite(values).all():
            raise InputFileError(f"<{element.tag}> has a NaN or infinite attribute", path=path)
        return values

    head = root.find("head")
    file_element = head.find("file") if head is not None else None
    fapu_element = head.find("fapu") if head is not None else None
    fapu_names = tuple(fapu_element.attrib) if fapu_element is not None else ()
    fapu = dict(zip(fapu_names, floats(fapu_element, fapu_names).tolist()))
    entities = tuple(
        FdpEntity(alias=e.get("alias", ""), category=e.get("category", ""),
                  mesh_files=tuple(m.get("file", "") for m in e.findall("mesh")),
                  binds=tuple(dict(b.attrib) for b in e.findall("bind")))
        for e in root.iter("entity"))
    items = []
    for element in root.iter("fdp"):
        try:
            indices = np.array((element.findtext("indices") or "").split(), dtype=np.int64)
            influences = tuple(FdpInfluence(fap=int(i.get("fap")) + 1, type=i.get("type", ""),
                                            weight=float(i.get("weight", 0.0)))
                               for i in element.findall("influence"))
            items.append(FdpItem(name=element.get("name", ""), affects=element.get("affects", ""),
                                 index=int(element.get("index")), indices=indices, influences=influences))
        except (TypeError, ValueError, OverflowError):
            raise InputFileError(f"<fdp name={element.get('name')!r}> has a missing or non-numeric "
                                 "index, indices or influence", path=path) from None
    return FdpFile(version=file_element.get("version", "") if file_element is not None else "",
                   fapu=fapu, translation=floats(head.find("translation") if head is not None else None,
                                                 ("x", "y", "z")),
                   rotation_axis_angle=floats(head.find("rotation") if head is not None else None,
                                              ("axis_x", "axis_y", "axis_z", "axis_angle")),
                   entities=entities, items=tuple(items))
