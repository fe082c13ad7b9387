"""Image files (textures, pictures): read to (h, w, 3) uint8 RGB, write PNG atomically."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from facereg.errors import InputFileError
from facereg.io.atomic import atomic_output

# Scan textures are large (8k x 8k is common); the decompression-bomb guard would refuse them.
Image.MAX_IMAGE_PIXELS = 40000 * 40000


def read_image(path: Path) -> np.ndarray:
    """(h, w, 3) uint8 RGB image; InputFileError for unreadable or corrupt files."""
    path = Path(path)
    try:
        with Image.open(path) as image:
            return np.asarray(image.convert("RGB"), dtype=np.uint8).copy()
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise InputFileError(f"cannot read image ({exc.__class__.__name__}: {exc}); is it a PNG or "
                             f"JPEG file?", path=path) from None


def png_bytes(image: np.ndarray) -> bytes:
    """The PNG encoding of an (h, w, 3|4) uint8 image."""
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image, dtype=np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def write_png(path: Path, image: np.ndarray) -> Path:
    """Write an (h, w, 3|4) uint8 image as PNG atomically."""
    with atomic_output(path, suffix=".png") as tmp:
        tmp.write_bytes(png_bytes(image))
    return Path(path)
