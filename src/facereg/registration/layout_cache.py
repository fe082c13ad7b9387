"""Arrays that depend only on the base model and the level count, computed once per machine.

The subdivision topology, the shared UV layout and its texel rasterisation are the same for every
scan registered with one base model, level count and texture size. They are kept in memory for
the life of the process and in ``<cache>/layouts/`` (:func:`facereg.paths.cache_dir`) across
processes, so a one-scan ``facereg register`` pays only for the scan.

Entries are ``.npz`` files named by a hash of everything the arrays depend on: a format version
(:data:`LAYOUT_CACHE_VERSION`, raised whenever an algorithm behind an entry changes), the entry
kind, and the inputs' bytes. Writes are atomic (temporary file, then rename), so a concurrent
reader never sees half a file; an unreadable or inconsistent entry is rebuilt silently; a cache
folder that cannot be written is ignored (the arrays are computed every time). Deleting the folder
is always safe.
"""

from __future__ import annotations

import hashlib
import io
import mmap
import os
import struct
import tempfile
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from facereg.paths import cache_dir

#: Part of every key: raise it when the subdivision, the UV layout or the texel raster changes.
LAYOUT_CACHE_VERSION = 2

_MEMORY: dict[str, dict[str, NDArray]] = {}
_MEMORY_LIMIT = 16   # entries; a process uses one or two topologies, the limit only bounds memory


def layout_key(kind: str, *parts) -> str:
    """A file-name-safe key for `kind` and its inputs (arrays by bytes, dtype and shape)."""
    digest = hashlib.blake2b(digest_size=12)
    digest.update(f"facereg-layout-v{LAYOUT_CACHE_VERSION}:{kind}".encode())
    for part in parts:
        if isinstance(part, np.ndarray):
            array = np.ascontiguousarray(part)
            digest.update(f"|{array.dtype.str}{array.shape}".encode())
            digest.update(array.tobytes())
        elif isinstance(part, bytes):
            digest.update(b"|b" + part)
        else:
            digest.update(f"|{part!r}".encode())
    return f"{kind}-{digest.hexdigest()}"


def layout_folder() -> Path:
    """``<cache>/layouts``: where the entries live."""
    return cache_dir() / "layouts"


def _read(path: Path, names: tuple[str, ...]) -> dict[str, NDArray] | None:
    try:
        # Our own file handle: np.load leaks its handle when the zip directory is unreadable.
        with open(path, "rb") as stream:
            with zipfile.ZipFile(stream) as archive:
                members = archive.infolist()
            if sorted(m.filename for m in members) != sorted(f"{name}.npy" for name in names):
                return None
            if all(m.compress_type == zipfile.ZIP_STORED for m in members):
                try:
                    mapped = _mapped_arrays(stream, members)
                except (OSError, ValueError):   # a file system without mmap: read it as np.load does
                    mapped = None
                if mapped is not None:
                    return {name: mapped[f"{name}.npy"] for name in names}
            stream.seek(0)
            with np.load(stream, allow_pickle=False) as data:   # a compressed entry (not ours)
                return {name: data[name] for name in names}
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        return None


#: A zip member's local header (APPNOTE 4.3.7): signature, versions, flags, sizes, name and extra lengths.
_LOCAL_HEADER = struct.Struct("<4s2B4HL2L2H")


def _mapped_arrays(stream, members) -> dict[str, NDArray] | None:
    """The arrays of an uncompressed .npz (``np.savez``) as read-only views of the file mapped in
    memory, by member name; None when a member is not a plain .npy array.

    What ``np.load`` gives without copying the file's bytes into new arrays (its 17 MB texel
    tables cost 15-40 ms that way on a fresh process, about 1 ms mapped; pages are read when
    used). As with a plain .npy file, the bytes are not checked against the zip's CRC: the
    entries are written atomically, and :func:`cached_layout`'s `check` tests their consistency.
    """
    size = os.fstat(stream.fileno()).st_size
    if size == 0:
        return None
    mapped = memoryview(mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ))
    arrays = {}
    for member in members:
        at = member.header_offset
        header = bytes(mapped[at:at + _LOCAL_HEADER.size])
        if len(header) != _LOCAL_HEADER.size or header[:4] != b"PK\x03\x04":
            return None
        fields = _LOCAL_HEADER.unpack(header)   # the name's and the extra field's lengths are the last two
        start = at + _LOCAL_HEADER.size + fields[-2] + fields[-1]
        data = mapped[start:start + member.file_size]
        if len(data) != member.file_size:
            return None
        head = io.BytesIO(bytes(data[:min(len(data), 1 << 16)]))
        version = np.lib.format.read_magic(head)
        if version not in ((1, 0), (2, 0), (3, 0)):
            return None
        reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = reader(head)
        count = int(np.prod(shape, dtype=np.int64))
        offset = head.tell()
        if dtype.hasobject or offset + count * dtype.itemsize != len(data):
            return None
        array = np.frombuffer(data, dtype=dtype, count=count, offset=offset)
        arrays[member.filename] = array.reshape(shape[::-1]).T if fortran else array.reshape(shape)
    return arrays


def _write(path: Path, arrays: dict[str, NDArray]) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handle, temporary = tempfile.mkstemp(prefix=path.stem + ".", suffix=".tmp", dir=path.parent)
        try:
            os.chmod(temporary, 0o644)   # like any other cache file (mkstemp makes it 0600)
            with os.fdopen(handle, "wb") as stream:
                np.savez(stream, **arrays)
            os.replace(temporary, path)
        except BaseException:
            Path(temporary).unlink(missing_ok=True)
            raise
    except OSError:
        pass   # read-only or full cache: the arrays are simply rebuilt next time


def cached_layout(key: str, names: tuple[str, ...], build: Callable[[], dict[str, NDArray]],
                  *, check: Callable[[dict[str, NDArray]], bool] | None = None) -> dict[str, NDArray]:
    """The arrays `names` of entry `key`: from memory, else from disk, else `build()` (then stored).

    Parameters
    ----------
    key : str
        From :func:`layout_key`.
    names : tuple of str
        The arrays the entry holds; a file holding other names is treated as corrupt.
    build : callable
        Computes the arrays (a dict with exactly `names`).
    check : callable, optional
        Extra consistency test of arrays read from disk (shapes, ranges); False -> rebuilt.

    Returns
    -------
    dict of read-only arrays.
    """
    if key in _MEMORY:
        return _MEMORY[key]
    path = layout_folder() / f"{key}.npz"
    arrays = _read(path, names) if path.is_file() else None
    if arrays is not None and check is not None:
        try:
            ok = bool(check(arrays))
        except (ValueError, IndexError, TypeError, KeyError):
            ok = False
        arrays = arrays if ok else None
    if arrays is None:
        arrays = {name: np.asarray(value) for name, value in build().items()}
        if set(arrays) != set(names):
            raise ValueError(f"layout entry {key}: built {sorted(arrays)}, expected {sorted(names)}")
        _write(path, arrays)
    for array in arrays.values():
        array.flags.writeable = False
    if len(_MEMORY) >= _MEMORY_LIMIT:
        _MEMORY.pop(next(iter(_MEMORY)))
    _MEMORY[key] = arrays
    return arrays


def clear_memory() -> None:
    """Forget the in-memory entries (tests; the disk entries stay)."""
    _MEMORY.clear()
