"""Image files (textures, pictures): read to (h, w, 3) uint8 RGB, write PNG atomically.

Size limit: Pillow's default decompression-bomb limit (:data:`MAX_TEXTURE_PIXELS`, about 89 Mpx, e.g.
9450 x 9450; an 8k x 8k scan texture passes). A larger image, or one that declares a larger size
in a small file, is refused with an InputFileError before it is decoded: a 1 MB PNG can declare
20000 x 20000 pixels and take gigabytes once decoded.
"""

from __future__ import annotations

import io
import re
import warnings
import zlib

from collections import OrderedDict
from pathlib import Path
from struct import error as struct_error

import numpy as np

from facereg.errors import InputFileError
from facereg.io.atomic import atomic_output

# Pillow is imported by the functions that decode or encode (it and its PNG plugin cost ~40 ms of
# start-up): `facereg info` reads a PNG texture's size from its header alone.

#: Largest image decoded (pixels): Pillow's default guard (``PIL.Image.MAX_IMAGE_PIXELS``,
#: 1024 ** 3 // 4 // 3), kept on purpose (see the module docstring).
MAX_TEXTURE_PIXELS = 89_478_485

_CACHE: OrderedDict[tuple, np.ndarray] = OrderedDict()
_CACHE_ENTRIES = 4


def decode_image(data: bytes | Path, *, path: Path | str) -> np.ndarray:
    """(h, w, 3) uint8 RGB image from encoded bytes (or a file); InputFileError naming `path`."""
    from PIL import Image, UnidentifiedImageError

    source = io.BytesIO(data) if isinstance(data, (bytes, bytearray, memoryview)) else data
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(source) as image:
                width, height = image.size
                if width * height > MAX_TEXTURE_PIXELS or width <= 0 or height <= 0:
                    raise Image.DecompressionBombError(f"{width} x {height} pixels")
                return np.asarray(image.convert("RGB"), dtype=np.uint8).copy()
    except (Image.DecompressionBombError, Image.DecompressionBombWarning) as exc:
        # Pillow's own refusal (over twice its limit) names only the pixel count.
        found = re.search(r"\((\d+) pixels\)", str(exc))
        size = f"{int(found.group(1)):,} pixels" if found else str(exc)
        raise InputFileError(f"image is too large to decode ({size}; the limit is "
                             f"{MAX_TEXTURE_PIXELS:,} pixels): resize the texture", path=path) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError, MemoryError,
            IndexError, TypeError, struct_error) as exc:
        raise InputFileError(f"cannot read image ({exc.__class__.__name__}: {exc}); is it a PNG or "
                             f"JPEG file?", path=path) from None


#: The PNG signature and the start of its first chunk, which must be the 13-byte IHDR.
_PNG_START = b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR"
#: (bit depth, colour type) pairs of the PNG standard, all of which Pillow opens.
_PNG_MODES = {(1, 0), (2, 0), (4, 0), (8, 0), (16, 0), (8, 2), (16, 2), (1, 3), (2, 3), (4, 3), (8, 3),
              (8, 4), (16, 4), (8, 6), (16, 6)}


def _png_header_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the IHDR chunk of a PNG file, or None when its first 33 bytes are not
    a well-formed PNG signature and IHDR (checksum, sizes, depth, colour type and methods, as
    Pillow checks them on opening); then Pillow reads the file and says what is wrong."""
    try:
        with open(path, "rb") as stream:
            head = stream.read(33)
    except OSError:
        return None
    if len(head) < 33 or not head.startswith(_PNG_START) or \
            zlib.crc32(head[12:29]) != int.from_bytes(head[29:33], "big"):
        return None
    width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    depth, colour, compression, filtering, interlace = head[24:29]
    if not (0 < width < 2 ** 31 and 0 < height < 2 ** 31) or (depth, colour) not in _PNG_MODES \
            or compression or filtering or interlace > 1:
        return None
    return width, height


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) in pixels of an image file from its header alone (nothing is decoded).

    The same refusals as :func:`decode_image` for an unreadable, unknown or too large image; a
    file whose pixel data is corrupt past the header is not detected. A PNG's header is read
    without Pillow.
    """
    path = Path(path)
    size = _png_header_size(path)
    if size is not None:
        width, height = size
    else:
        from PIL import Image, UnidentifiedImageError

        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", Image.DecompressionBombWarning)
                with Image.open(path) as image:
                    width, height = image.size
        except (Image.DecompressionBombError, Image.DecompressionBombWarning):
            width = height = -1
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError, MemoryError,
                IndexError, TypeError, struct_error) as exc:
            raise InputFileError(f"cannot read image ({exc.__class__.__name__}: {exc}); is it a PNG or "
                                 f"JPEG file?", path=path) from None
    if width * height > MAX_TEXTURE_PIXELS or width <= 0 or height <= 0:
        raise InputFileError(f"image is too large to decode ({max(width * height, 0):,} pixels; the limit "
                             f"is {MAX_TEXTURE_PIXELS:,} pixels): resize the texture", path=path)
    return width, height


def read_image(path: Path) -> np.ndarray:
    """(h, w, 3) uint8 RGB image, read-only; InputFileError for unreadable, corrupt or huge files.

    Decoded once per process for a given file version (path, size, modification time): reading the
    same texture again returns the same array.
    """
    path = Path(path)
    try:
        stat = path.stat()
    except OSError as exc:
        raise InputFileError(f"cannot read image: {exc.strerror or exc}", path=path) from None
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    image = _CACHE.get(key)
    if image is None:
        image = decode_image(path, path=path)
        image.flags.writeable = False
        _CACHE[key] = image
        while len(_CACHE) > _CACHE_ENTRIES:
            _CACHE.popitem(last=False)
    else:
        _CACHE.move_to_end(key)
    return image


#: zlib settings of the PNGs written. Run-length deflate after PNG's row filters encodes 4-6x faster
#: than Pillow's default (level 6) and, measured on baked 1024^2 textures and scan photos, gives
#: files as small or smaller (a 1024^2 baked texture: 69 ms / 688 KB against 330 ms / 726 KB);
#: any PNG reader decodes it, pixels are unchanged.
_PNG_OPTIONS = {"compress_level": 1, "compress_type": zlib.Z_RLE}


def png_bytes(image: np.ndarray) -> bytes:
    """The PNG encoding of an (h, w, 3|4) uint8 image (lossless; fast run-length deflate)."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(buffer, format="PNG", **_PNG_OPTIONS)
    return buffer.getvalue()


def write_png(path: Path, image: np.ndarray) -> Path:
    """Write an (h, w, 3|4) uint8 image as PNG atomically."""
    with atomic_output(path, suffix=".png") as tmp:
        tmp.write_bytes(png_bytes(image))
    return Path(path)
