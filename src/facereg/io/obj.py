"""Wavefront OBJ (+ MTL + texture image) reader and writer.

Our own reader, not trimesh's, because a registered mesh must come back with its vertices in the
order they were written: trimesh's OBJ loader splits vertices at UV seams and renumbers them
(``maintain_order=True`` keeps the order only when every vertex has one UV). Handles ``v`` (with
optional per-vertex RGB), ``vt``, ``f`` in every index form (``v``, ``v/vt``, ``v//vn``,
``v/vt/vn``, negative indices), quads and polygons (fan-triangulated), ``mtllib`` / ``usemtl`` /
``map_Kd``; tabs, runs of spaces and CR/CRLF line ends.

Speed: the reader works on the whole buffer with numpy (lines split once, classified by keyword,
each kind's numbers parsed in one call, faces grouped by shape); bench/mesh_io.py measures it at
2-4x the floor (the bytes read and the ``v`` block parsed by one np.fromstring), 4-6x faster than
the previous per-line Python parser, 2-3x faster than trimesh's loader, and about 3x faster than
libigl's C++ ``readOBJ`` (which also refuses files that mix triangles and quads). The writer makes
its digits with numpy too (:func:`format_rows`), the same text as Python's %-formatting.

Corrupt files: a number that does not parse, a face index out of range and a last line cut short
(the file ends without a line end and its last statement has fewer tokens or slashes than the one
before)
raise InputFileError naming the line.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np

from facereg.errors import InputFileError, MeshQualityError
from facereg.io.atomic import atomic_output
from facereg.io.image import image_size, png_bytes, read_image

_MAP_OPTIONS_WITH_ARGS = {"-blendu": 1, "-blendv": 1, "-bm": 1, "-boost": 1, "-cc": 1, "-clamp": 1,
                          "-imfchan": 1, "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1}


_V, _VT, _VN, _F = 1, 2, 3, 4
_KIND_NAMES = {_V: "vertex", _VT: "texture coordinate", _VN: "normal", _F: "face"}
_SPACE, _SLASH = 32, 47
_POWERS_OF_TEN = 10.0 ** np.arange(23)


def _clip(text: str, size: int = 60) -> str:
    """`text` shortened for a one-line message (a corrupt file can have megabyte-long lines)."""
    return text if len(text) <= size else text[:size - 3] + "..."


def _decode(data: bytes) -> str:
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        return data.decode("latin-1")


def _normalise(data: bytes) -> bytes:
    """One space between tokens, none at line starts or ends, ``\n`` line ends; line numbers kept."""
    if b"\r" in data:
        data = data.replace(b"\r\n", b"\n").replace(b"\r", b"\n")
    if b"\t" in data or b"\x0b" in data or b"\x0c" in data:
        data = re.sub(rb"[\t\x0b\x0c]", b" ", data)
    buf = np.frombuffer(data, dtype=np.uint8)
    space, line_end = buf == _SPACE, buf == 10
    # Two-byte searches with numpy: bytes.find is slow for needles made of the commonest byte.
    if len(buf) > 1 and (np.any(space[1:] & (space[:-1] | line_end[:-1])) or space[0]
                         or np.any(space[:-1] & line_end[1:]) or space[-1]):
        data = re.sub(rb" {2,}", b" ", data)
        data = data.replace(b"\n ", b"\n").replace(b" \n", b"\n").strip(b" ")
    return data


class _Lines:
    """The lines of a normalised OBJ buffer as byte ranges, classified by statement (numpy only)."""

    def __init__(self, data: bytes):
        self.data = data
        n = len(data)
        # Lines as if the buffer were padded with b"\n\0\0": a line end after the last line (an
        # empty last line when the data ends with one), and bytes to look at past short lines.
        if n and data.endswith(b"\n"):
            # No padded copy (the file's size again): every statement line ends inside the data,
            # and the bytes past its end read as the padding's (data[-1] is the pad's "\n").
            self.buf = np.frombuffer(data, dtype=np.uint8)
            ends = np.append(np.flatnonzero(self.buf == 10), n)
        else:
            self.buf = np.frombuffer(data + b"\n\0\0", dtype=np.uint8)
            ends = np.flatnonzero(self.buf[:n + 1] == 10)
        self.starts = np.concatenate(([0], ends[:-1] + 1))
        self.ends = ends                                   # index of each line's "\n"
        c0, c1, c2 = (self._padded_bytes(self.starts + k) for k in range(3))
        lone = self.ends - self.starts == 1                # "v" or "f" without anything after it
        self.kind = np.zeros(len(self.starts), dtype=np.int8)
        self.kind[(c0 == 118) & ((c1 == _SPACE) | lone)] = _V
        self.kind[(c0 == 118) & (c1 == 116) & ((c2 == _SPACE) | (c2 == 10))] = _VT
        self.kind[(c0 == 118) & (c1 == 110) & ((c2 == _SPACE) | (c2 == 10))] = _VN
        self.kind[(c0 == 102) & ((c1 == _SPACE) | lone)] = _F

    def _padded_bytes(self, index: np.ndarray) -> np.ndarray:
        """Bytes at `index` of the data padded with b"\n\0\0"."""
        n = len(self.data)
        if len(self.buf) > n:                              # the padded copy
            return self.buf[index]
        out = self.buf[np.minimum(index, n - 1)]           # data[-1] is "\n", as the pad's first byte
        out[index > n] = 0
        return out

    def rows(self, kind: int) -> np.ndarray:
        return np.flatnonzero(self.kind == kind)

    def text(self, row: int) -> str:
        return _decode(self.data[self.starts[row]:self.ends[row]])

    def block(self, rows: np.ndarray, skip: int) -> tuple[np.ndarray, np.ndarray]:
        """The bytes of `rows` (each with its line end) and where each row starts in them.

        The first `skip` bytes of every row (the statement keyword) are blanked to spaces.
        """
        starts, ends = self.starts[rows], self.ends[rows]
        lengths = ends - starts + 1
        offsets = np.cumsum(lengths) - lengths
        if len(rows) and np.all(starts[1:] == ends[:-1] + 1):     # consecutive lines: one slice
            block = self.buf[starts[0]:ends[-1] + 1].copy()
        else:
            block = self.buf[np.arange(int(lengths.sum())) + np.repeat(starts - offsets, lengths)]
        for k in range(skip):
            block[np.minimum(offsets + k, offsets + lengths - 1)] = _SPACE
        return block, offsets

    def count(self, block: np.ndarray, offsets: np.ndarray, byte: int) -> np.ndarray:
        """Occurrences of `byte` in each row of `block`."""
        if not len(offsets):
            return np.zeros(0, dtype=np.int64)
        return np.add.reduceat(block == byte, offsets, dtype=np.int32)


def _fromstring(data: bytes, dtype) -> np.ndarray | None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            return np.fromstring(data, dtype=dtype, sep=" ")
        except (ValueError, DeprecationWarning):
            return None


def _parse_numbers(block: np.ndarray, *, integers: bool = False) -> np.ndarray | None:
    """All whitespace-separated numbers of `block` as float64 (int64 with `integers`), None if any
    is malformed.

    numpy parses integers about 8x faster than floats, so plain decimals (``-12.345``) are parsed
    as integer mantissas with the point removed and divided by 10**(digits after the point): both
    are exact doubles (mantissa < 2**53, 10**k for k <= 22), so the correctly rounded quotient is
    the very double strtod gives. Other forms (exponents, nan, many digits) take np.fromstring.
    """
    data = block.tobytes()
    if integers:
        return _fromstring(data, np.int64)
    if b"e" in data or b"E" in data or b"n" in data or b"N" in data:
        return _fromstring(data, np.float64)
    separator = (block == _SPACE) | (block == 10)
    inside = ~separator
    starts = np.flatnonzero(inside[1:] & separator[:-1]) + 1
    ends = np.flatnonzero(inside[:-1] & separator[1:]) + 1
    if len(block) and inside[0]:
        starts = np.concatenate(([0], starts))
    if len(block) and inside[-1]:
        ends = np.append(ends, len(block))
    dots = np.flatnonzero(block == 46)
    token_of_dot = np.searchsorted(starts, dots, side="right") - 1
    if len(starts) != len(ends) or np.any(np.diff(token_of_dot) == 0) or np.any(token_of_dot < 0):
        return _fromstring(data, np.float64)          # two points in a token: let strtod judge
    fraction = np.zeros(len(starts), dtype=np.int64)
    fraction[token_of_dot] = ends[token_of_dot] - dots - 1
    mantissa = _fromstring(np.delete(block, dots).tobytes() if len(dots) else data, np.int64)
    if mantissa is None or len(mantissa) != len(starts) or not len(starts) \
            or fraction.max() > 22 or np.abs(mantissa).max() >= 2**53:
        return _fromstring(data, np.float64)
    values = mantissa / _POWERS_OF_TEN[fraction]
    negative = block[starts] == 45
    values[negative] = -np.abs(values[negative])      # "-0.000" is -0.0, as strtod reads it
    return values


def _bad_row(lines: _Lines, rows: np.ndarray, width: int, *, what: str, path: Path):
    """The InputFileError for the first of `rows` that does not hold `width` numbers."""
    for row in rows:
        text = lines.text(row).split(" ", 1)[1] if " " in lines.text(row) else ""
        try:
            numbers = [float(t) for t in text.split()]
        except ValueError:
            numbers = []
        if len(numbers) < width:
            return InputFileError(f"line {row + 1}: cannot read {what} {_clip(text)!r} (corrupt or truncated "
                                  f"file?)", path=path)
    return InputFileError(f"cannot read the {what} lines (corrupt file?)", path=path)


def _floats(lines: _Lines, kind: int, width: int, *, path: Path) -> np.ndarray:
    """The numbers of every `kind` line, (rows, k) with k >= width (k = per-row count when uniform)."""
    rows = lines.rows(kind)
    what = _KIND_NAMES[kind]
    if not len(rows):
        return np.zeros((0, width))
    skip = 1 if kind == _V else 2
    block, offsets = lines.block(rows, skip)
    per_row = lines.count(block, offsets, _SPACE) - skip     # the keyword's letters are spaces now
    values = _parse_numbers(block)
    if values is None or values.size != int(per_row.sum()) or per_row.min() < width:
        raise _bad_row(lines, rows, width, what=what, path=path)
    if np.all(per_row == per_row[0]):
        return values.reshape(len(rows), int(per_row[0]))
    first = (np.cumsum(per_row) - per_row)[:, None] + np.arange(width)
    return values[first]


def _face_corner_rows(lines: _Lines, rows: np.ndarray, *, path: Path, v_before, t_before):
    """Per-line parse of faces whose corners mix index forms (``1/1 2 3/3``): (v, t) index lists."""
    v_rows, t_rows = [], []
    for row, vb, tb in zip(rows, v_before, t_before):
        v, t = [], []
        for token in lines.text(row).split()[1:]:
            parts = token.split("/")
            try:
                v.append(int(parts[0]))
                t.append(int(parts[1]) if len(parts) > 1 and parts[1] else 0)
            except ValueError:
                raise InputFileError(f"line {row + 1}: cannot read face corner {_clip(token)!r} (corrupt or "
                                     f"truncated file?)", path=path) from None
        v_rows.append([x if x > 0 else vb + x + 1 for x in v])
        t_rows.append([x if x > 0 else (tb + x + 1 if x < 0 else 0) for x in t])
    return np.array(v_rows, dtype=np.int64), np.array(t_rows, dtype=np.int64)


def _bad_corner(lines: _Lines, rows: np.ndarray, *, path: Path) -> InputFileError:
    for row in rows:
        for token in lines.text(row).split()[1:]:
            try:
                [int(part) for part in token.split("/") if part]
            except ValueError:
                return InputFileError(f"line {row + 1}: cannot read face corner {_clip(token)!r} (corrupt or "
                                      f"truncated file?)", path=path)
    return InputFileError(f"line {rows[0] + 1}: cannot read the face lines (corrupt file?)", path=path)


def _parse_faces(lines: _Lines, *, path: Path, vertex_count: int, uv_count: int):
    """Every ``f`` line -> triangles (0-based), uv triangles or None; fan-triangulated, file order."""
    rows = lines.rows(_F)
    block, offsets = lines.block(rows, 1)
    corners = lines.count(block, offsets, _SPACE) - 1
    # One slash mask serves the counts, the "//" test and the replacement below (bytes.find of
    # "//" over the whole file costs more than all three: a slash starts every other token).
    slash = block == _SLASH
    slashes = np.add.reduceat(slash, offsets, dtype=np.int32) if len(offsets) else np.zeros(0, dtype=np.int32)
    pair = np.zeros(len(block), dtype=bool)
    np.logical_and(slash[:-1], slash[1:], out=pair[:-1])
    if pair.any():
        doubles = np.add.reduceat(pair, offsets, dtype=np.int32)
    else:
        doubles = np.zeros(len(offsets), dtype=np.int32)
    # Numbers of v and vt lines before each face line: negative indices are relative to them.
    v_before = np.searchsorted(lines.rows(_V), rows)
    t_before = np.searchsorted(lines.rows(_VT), rows)
    np.copyto(block, _SPACE, where=slash)
    lengths = np.diff(np.append(offsets, len(block)))
    limit = 2**21 - 1     # wider counts (a corrupt line) fall to the per-line path below
    keys = (np.minimum(corners, limit).astype(np.int64) << 42) | (np.minimum(slashes, limit).astype(np.int64) << 21) \
        | np.minimum(doubles, limit)
    shapes = keys[:1] if len(keys) and np.all(keys == keys[0]) else np.unique(keys)
    tri_v, tri_t, tri_row = [], [], []
    for key in shapes:
        corner_count, slash_count, double_count = int(key >> 42), int(key >> 21) & (2**21 - 1), \
            int(key) & (2**21 - 1)
        members = np.flatnonzero(keys == key) if len(shapes) > 1 else np.arange(len(rows))
        if corner_count < 3:
            raise InputFileError(f"line {rows[members[0]] + 1}: a face needs at least 3 corners", path=path)
        if slash_count == 0:
            per_corner, uv_at = 1, None
        elif slash_count == corner_count and double_count == 0:
            per_corner, uv_at = 2, 1
        elif slash_count == 2 * corner_count and double_count == corner_count:
            per_corner, uv_at = 2, None           # v//vn
        elif slash_count == 2 * corner_count and double_count == 0:
            per_corner, uv_at = 3, 1
        else:
            per_corner = 0
        if per_corner:
            if len(members) == len(rows):
                part = block
            else:
                member = np.zeros(len(rows), dtype=bool)
                member[members] = True
                part = block[np.repeat(member, lengths)]
            values = _parse_numbers(part, integers=True)
            if values is None or values.size != len(members) * corner_count * per_corner:
                raise _bad_corner(lines, rows[members], path=path)
            if np.any(np.abs(values) >= 2**31):        # also numbers numpy saturated at int64
                raise _bad_corner_range(lines, rows[members], path=path)
            values = values.reshape(len(members), corner_count, per_corner)
            v_idx = values[:, :, 0]
            v_idx = np.where(v_idx < 0, v_before[members, None] + v_idx + 1, v_idx)
            if uv_at is None:
                t_idx = np.zeros_like(v_idx)
            else:
                t_idx = values[:, :, uv_at]
                t_idx = np.where(t_idx < 0, t_before[members, None] + t_idx + 1, t_idx)
        else:
            v_idx, t_idx = _face_corner_rows(lines, rows[members], path=path, v_before=v_before[members],
                                             t_before=t_before[members])
        # Fan triangulation (0, i, i+1): exact for convex quads, the scanner and ICT case.
        fan = np.array([[0, i, i + 1] for i in range(1, corner_count - 1)])
        tri_v.append(v_idx[:, fan].reshape(-1, 3))
        tri_t.append(t_idx[:, fan].reshape(-1, 3))
        tri_row.append(np.repeat(members, len(fan)))
    if len(shapes) == 1:
        faces, uv_faces, face_rows = tri_v[0] - 1, tri_t[0] - 1, rows[tri_row[0]]
    else:
        order = np.argsort(np.concatenate(tri_row), kind="stable")   # keep the file's face order
        faces = np.concatenate(tri_v)[order] - 1
        uv_faces = np.concatenate(tri_t)[order] - 1
        face_rows = rows[np.concatenate(tri_row)[order]]
    bad = (faces < 0) | (faces >= vertex_count)
    if bad.any():
        k = int(np.argmax(bad.any(axis=1)))
        raise InputFileError(f"line {face_rows[k] + 1}: face refers to vertex {int(faces[k][bad[k]][0]) + 1}, "
                             f"but the file has {vertex_count} vertices (corrupt or truncated file?)",
                             path=path)
    if uv_count and (uv_faces >= 0).all():
        if (uv_faces >= uv_count).any():
            k = int(np.argmax((uv_faces >= uv_count).any(axis=1)))
            raise InputFileError(f"line {face_rows[k] + 1}: face refers to texture coordinate "
                                 f"{int(uv_faces[k].max()) + 1}, but the file has {uv_count}", path=path)
        return faces, uv_faces
    return faces, None


def _bad_corner_range(lines: _Lines, rows: np.ndarray, *, path: Path) -> InputFileError:
    for row in rows:
        for token in lines.text(row).split()[1:]:
            if any(part and not (re.fullmatch(r"-?[0-9]{1,10}", part) and abs(int(part)) < 2**31)
                   for part in token.split("/")):
                return InputFileError(f"line {row + 1}: face corner {_clip(token)!r} is not an index "
                                      f"(corrupt file?)", path=path)
    return InputFileError(f"line {rows[0] + 1}: a face corner is not an index (corrupt file?)", path=path)


def _check_last_line(lines: _Lines, *, ends_with_newline: bool, path: Path) -> None:
    """A file cut mid-line: its last statement has another shape than the one before it."""
    if ends_with_newline or not len(lines.kind):
        return
    last = len(lines.kind) - 1
    kind = int(lines.kind[last])
    if kind == 0:
        return
    before = np.flatnonzero(lines.kind[:last] == kind)
    if not len(before):
        return
    previous, text = lines.text(before[-1]), lines.text(last)
    # A cut only removes: fewer tokens or slashes than the line before (a quad after triangles is fine).
    if text.count(" ") < previous.count(" ") or text.count("/") < previous.count("/") \
            or (text.count("/") == previous.count("/") and text.count("//") != previous.count("//")):
        raise InputFileError(f"line {last + 1}: the last line {_clip(text)!r} is cut short (the file ends "
                             "without a line end; truncated file?)", path=path)


def _read_mtl_texture(mtl_path: Path, *, obj_path: Path) -> tuple[Path | None, str | None]:
    """The map_Kd image of the first material that has one."""
    if not mtl_path.is_file():
        raise InputFileError(f"material file {mtl_path.name!r} named by mtllib is missing; put it "
                             f"beside the OBJ or pass --no-texture", path=obj_path)
    for raw in _decode(mtl_path.read_bytes()).splitlines():
        tokens = raw.strip().split()
        if tokens and tokens[0].lower() == "map_kd" and len(tokens) > 1:
            rest, i = tokens[1:], 0
            while i < len(rest) and rest[i] in _MAP_OPTIONS_WITH_ARGS:
                i += 1 + _MAP_OPTIONS_WITH_ARGS[rest[i]]
            name = " ".join(rest[i:]).replace("\\", "/")
            if not name or "\0" in name:
                return None, None
            return mtl_path.parent / name, name
    return None, None


def _mtllibs(data: bytes) -> list[str]:
    """Names on ``mtllib`` lines (bytes.find: a regex over a 30 MB file costs a fifth of a second)."""
    names, at = [], data.find(b"mtllib ")
    while at >= 0:
        end = data.find(b"\n", at)
        end = len(data) if end < 0 else end
        if at == 0 or data[at - 1] == 10:
            names.append(_decode(data[at + 7:end]).strip())
        at = data.find(b"mtllib ", end)
    return names


def read_obj(path: Path, *, load_texture: bool = True) -> dict:
    """Read an OBJ file into FaceMesh keyword arrays (vertices in the file's unit).

    The whole file is parsed with numpy at C speed: lines are split once, classified by their
    keyword, and the numbers of each kind are parsed in one call; faces are grouped by shape
    (corner count, index form) and each group is parsed at once. Only faces whose corners mix
    index forms go through a per-line path.

    Returns a dict with ``vertices``, ``faces`` and, when present, ``uv``/``face_uv``,
    ``texture``/``texture_name`` and ``vertex_colors``.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputFileError(f"cannot read: {exc.strerror or exc}", path=path) from None
    data = _normalise(raw)
    lines = _Lines(data)
    # An OBJ with texture coordinates: its texture is decoded while the OBJ is parsed.
    texture = _TexturePrefetch(data, path=path) if load_texture and np.any(lines.kind == _VT) else None
    try:
        return _read_obj_arrays(lines, raw, path=path, load_texture=load_texture, texture=texture)
    finally:
        if texture is not None:
            texture.close()


class _TexturePrefetch:
    """The texture an OBJ names, decoded on a second thread while the OBJ is parsed.

    Pillow releases the GIL while it inflates a PNG (or decodes a JPEG), so on a free second core
    the decode (30-50 ms CPU for a scan's 800 x 1000 photo) leaves the wall time (on a fully loaded
    machine the threads only take turns). The image path is looked up here,
    but its errors (a missing material file or image) and the decoder's are raised by
    :meth:`result`, where :func:`read_obj` raised them before: after the OBJ's own errors.
    """

    def __init__(self, data: bytes, *, path: Path):
        self.error: BaseException | None = None
        self.image_path: Path | None = None
        self._pool = self._future = None
        try:
            self.image_path = _texture_path(data, path=path)
        except Exception as exc:   # raised where the texture is needed, as before
            self.error = exc
            return
        if self.image_path is not None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1)
            self._future = self._pool.submit(read_image, self.image_path)

    def result(self) -> tuple[Path | None, np.ndarray | None]:
        """(image path, decoded image), or (None, None) when the OBJ names none."""
        if self.error is not None:
            raise self.error
        return self.image_path, (self._future.result() if self._future is not None else None)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)


def _read_obj_arrays(lines: _Lines, raw: bytes, *, path: Path, load_texture: bool,
                     texture: _TexturePrefetch | None) -> dict:
    data = lines.data
    _check_last_line(lines, ends_with_newline=raw.endswith((b"\n", b"\r")), path=path)
    vertices = _floats(lines, _V, 3, path=path)
    out: dict = {}
    if vertices.shape[1] >= 6:
        colors = np.clip(vertices[:, 3:6], 0.0, 255.0)     # before scaling: no overflow on 1e308
        if not np.isfinite(colors).all():
            raise MeshQualityError("vertex colours contain NaN or infinite values; repair or re-export "
                                   "the scan", path=path)
        out["vertex_colors"] = np.clip(np.round(colors * (255.0 if colors.max() <= 1.0 else 1.0)),
                                       0, 255).astype(np.uint8)
    vertices = np.ascontiguousarray(vertices[:, :3])
    if len(vertices) == 0 or not np.any(lines.kind == _F):
        raise MeshQualityError("no vertices or no faces: facereg needs a triangle or quad mesh "
                               "(point clouds are not supported)", path=path)
    uv = np.ascontiguousarray(_floats(lines, _VT, 2, path=path)[:, :2])
    faces, uv_faces = _parse_faces(lines, path=path, vertex_count=len(vertices), uv_count=len(uv))
    out.update(vertices=vertices, faces=faces)
    if uv_faces is not None:
        out.update(uv=uv, face_uv=uv_faces)
    if load_texture and uv_faces is not None:
        if texture is not None:
            image_path, image = texture.result()
        else:
            image_path = _texture_path(data, path=path)
            image = read_image(image_path) if image_path is not None else None
        if image_path is not None:
            out["texture"] = image
            out["texture_name"] = image_path.name
    return out


def _texture_path(data: bytes, *, path: Path) -> Path | None:
    """The texture image the OBJ `data` (of `path`) names through its first material with a map_Kd."""
    for lib in _mtllibs(data):
        image_path, name = _read_mtl_texture(path.parent / lib, obj_path=path)
        if image_path is not None:
            if not image_path.is_file():
                raise MeshQualityError(f"texture image {name!r} named in {lib} is missing; put it "
                                       f"beside the material file or pass --no-texture", path=path)
            return image_path
    return None


def obj_texture_size(path: Path) -> tuple[int, int] | None:
    """(width, height) px of the texture image an OBJ names (read from the image's header), or None.

    What :func:`read_obj` would decode, without decoding it (`facereg info`); the same errors for a
    missing material file or image. Whether the OBJ has texture coordinates is not checked here.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise InputFileError(f"cannot read: {exc.strerror or exc}", path=path) from None
    # Only the lines that name a material library, normalised as read_obj normalises the whole file.
    lines, at = [], raw.find(b"mtllib")
    while at >= 0:
        start = max(raw.rfind(b"\n", 0, at), raw.rfind(b"\r", 0, at)) + 1
        ends = [end for end in (raw.find(b"\n", at), raw.find(b"\r", at)) if end >= 0]
        end = min(ends) if ends else len(raw)
        lines.append(raw[start:end])
        at = raw.find(b"mtllib", end)
    image_path = _texture_path(_normalise(b"\n".join(lines)), path=path) if lines else None
    return None if image_path is None else image_size(image_path)


_FIXED = re.compile(r"%\.(\d)f")


def _fixed_rows(prefix: str, values: np.ndarray, decimals: int, separators: bytes) -> str | None:
    """Rows ``prefix`` + each value as ``%.<decimals>f`` (``%d`` for integer arrays) + its separator.

    Digits are made with numpy in fixed-width fields that are then compacted: ~10x faster than
    Python's %-formatting and the same text, because the one step that could differ, rounding
    value * 10**decimals, is redone by Python's own formatting wherever it is within rounding
    error of a tie. None when values are not finite or too large (the caller %-formats them).
    """
    n, k = values.shape
    integers = values.dtype.kind in "iu"
    if integers:
        if np.abs(values).max(initial=0) >= 2**53:
            return None
        digits = np.abs(values).astype(np.int64)
        negative = values < 0
    else:
        if not np.isfinite(values).all():
            return None
        scaled = values * 10.0**decimals
        if np.abs(scaled).max(initial=0.0) >= 2**52:
            return None
        digits = np.rint(np.abs(scaled)).astype(np.int64)
        # Rounding of the scaled value may differ from the exact decimal rounding only near ties.
        near_tie = np.abs(np.abs(scaled) - np.floor(np.abs(scaled)) - 0.5) < 1e-6
        for i, j in zip(*np.nonzero(near_tie)):
            digits[i, j] = int(("%.*f" % (decimals, abs(float(values[i, j])))).replace(".", ""))
        negative = np.signbit(values)     # "%.6f" % -1e-9 is "-0.000000"
    if digits.size == 0:
        return None
    scale = 10**decimals
    integer_part, fraction = np.divmod(digits, scale) if decimals else (digits, None)
    int_digits = len(str(int(integer_part.max())))     # field width from the data: fewer passes
    if int_digits < 10:
        integer_part = integer_part.astype(np.int32)
    fraction_width = decimals + 1 if decimals else 0   # the point and its digits
    width = 1 + int_digits + fraction_width + 1        # sign, integer digits, fraction, separator
    fields = np.empty((width, n, k), dtype=np.uint8)   # place-major: each place a contiguous plane
    if decimals:
        rest = fraction.astype(np.int32) if decimals < 10 else fraction
        for place in range(width - 2, width - 2 - decimals, -1):
            rest, digit = np.divmod(rest, 10)
            fields[place] = digit
            fields[place] += 48
        fields[width - 2 - decimals] = 46
    length = np.ones(integer_part.shape, dtype=np.int8)     # digits of the integer part
    for power in range(1, int_digits):
        length += integer_part >= 10**power
    rest = integer_part
    for place in range(int_digits, 0, -1):
        rest, digit = np.divmod(rest, 10)
        fields[place] = digit
        fields[place] += 48
    fields[0] = 45
    fields[width - 1] = np.frombuffer(separators, dtype=np.uint8)[None, :]
    column = np.arange(width)[:, None, None]
    keep = column >= (int_digits + 1 - length)[None]
    keep[0] = negative
    fields = np.moveaxis(fields, 0, 2)
    keep = np.moveaxis(keep, 0, 2)
    head = np.frombuffer(prefix.encode(), dtype=np.uint8)
    rows = np.concatenate([np.broadcast_to(head, (n, len(head))), fields.reshape(n, -1)], axis=1)
    mask = np.concatenate([np.ones((n, len(head)), dtype=bool), keep.reshape(n, -1)], axis=1)
    return rows[mask].tobytes().decode("ascii")


def format_rows(prefix: str, array: np.ndarray, fmt: str) -> str:
    """OBJ lines ``prefix v1 v2 ...`` for each row of `array`, each value formatted with `fmt`.

    ``%.<d>f`` and ``%d`` formats are made with numpy (:func:`_fixed_rows`, same text); others,
    and arrays with NaN or huge values, with one %-format over the whole array (both run in C).
    """
    array = np.asarray(array)
    if len(array) == 0:
        return ""
    array = array.reshape(len(array), -1)
    fixed = _FIXED.fullmatch(fmt)
    if (fixed or fmt == "%d") and (fmt != "%d" or array.dtype.kind in "iu"):
        separators = b" " * (array.shape[1] - 1) + b"\n"
        text = _fixed_rows(prefix + " ", array, int(fixed.group(1)) if fixed else 0, separators)
        if text is not None:
            return text
    line = prefix + " " + " ".join([fmt] * array.shape[1]) + "\n"
    return (line * len(array)) % tuple(array.ravel().tolist())


def format_faces(faces: np.ndarray, face_uv: np.ndarray | None) -> str:
    """``f`` lines (1-based) for triangles, with per-corner UV indices when given."""
    if face_uv is None:
        return format_rows("f", faces + 1, "%d")
    corners = np.stack([faces + 1, face_uv + 1], axis=2).reshape(len(faces), 6).astype(np.int64)
    text = _fixed_rows("f ", corners, 0, b"/ / /\n")
    if text is not None:
        return text
    return ("f %d/%d %d/%d %d/%d\n" * len(faces)) % tuple(corners.ravel().tolist())


def write_obj(path: Path, mesh, *, header: str = "written by facereg") -> list[Path]:
    """Write `mesh` as OBJ (+ MTL + PNG when it has a texture), atomically; vertex order kept.

    Vertices are written in mm; UVs per corner, so seams survive. Returns the files written.
    """
    path = Path(path)
    parts = [f"# {line}\n" for line in header.splitlines()]
    written = [path]
    has_texture = mesh.texture is not None and mesh.uv is not None
    if has_texture:
        mtl_path, png_path = path.with_suffix(".mtl"), path.with_suffix(".png")
        parts.append(f"mtllib {mtl_path.name}\n")
        # Encoded while the text below is formatted: Pillow's PNG encoder releases the GIL
        # (~60 ms for a 1024^2 texture off the wall time on a second core; same bytes).
        from concurrent.futures import ThreadPoolExecutor

        encoder = ThreadPoolExecutor(max_workers=1)
        png = encoder.submit(png_bytes, mesh.texture)
        encoder.shutdown(wait=False)   # the one job still runs; its thread ends with it
    if mesh.vertex_colors is not None and not has_texture:
        parts.append(format_rows("v", np.hstack([mesh.vertices, mesh.vertex_colors / 255.0]), "%.6f"))
    else:
        parts.append(format_rows("v", mesh.vertices, "%.6f"))
    if mesh.uv is not None:
        parts.append(format_rows("vt", mesh.uv, "%.7f"))
    if has_texture:
        parts.append("usemtl material_0\n")
    parts.append(format_faces(mesh.faces, mesh.face_uv))
    if has_texture:
        data = png.result()
        with atomic_output(png_path, suffix=".png") as tmp:
            tmp.write_bytes(data)
        with atomic_output(mtl_path) as tmp:
            tmp.write_text("newmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nillum 1\n"
                           f"map_Kd {png_path.name}\n")
        written += [mtl_path, png_path]
    with atomic_output(path) as tmp:
        tmp.write_text("".join(parts))
    return written
