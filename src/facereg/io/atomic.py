"""Atomic output: write to a temporary file beside the target, then rename over it.

A crash or an error never leaves a half-written output, and an existing file is replaced in one step
(as pip does in ``pip/_internal/utils/filesystem.py``).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import Iterator

#: Temporary files and folders start with this and the writing process's id (see `temp_name`).
TEMP_PREFIX = ".facereg-tmp-"


def temp_name(name: str) -> str:
    """Name of a temporary file or folder for `name`, owned by this process.

    :func:`facereg.io.outputs.clean_stale` removes the ones whose process is gone.
    """
    return f"{TEMP_PREFIX}{os.getpid()}-{name}"


@contextlib.contextmanager
def atomic_output(path: Path | str, *, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in the target's folder; on success it replaces `path`.

    The temporary file keeps the target's suffix, so writers that choose a format by extension
    (imageio, trimesh) do the right thing.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=temp_name(path.stem) + ".",
                                    suffix=suffix if suffix is not None else path.suffix)
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp makes 0600 files; outputs should get the usual permissions (0666 less the umask).
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write_bytes(path: Path | str, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    with atomic_output(path) as tmp:
        tmp.write_bytes(data)


def atomic_write_text(path: Path | str, text: str) -> None:
    """Write UTF-8 `text` to `path` atomically."""
    atomic_write_bytes(path, text.encode("utf-8"))
