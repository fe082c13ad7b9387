"""Where facereg finds shared data and keeps derived data.

Two folders matter outside the repository:

* the **cache** (``$FACEREG_CACHE``, default ``~/.cache/facereg``): derived data facereg can always
  rebuild (the ICT model's compact binary, the extracted menpo3d sample, ...); safe to delete;
* the **shared data** folder (``$FACEREG_SHARED``, default ``../shared`` beside the repository):
  read-only inputs such as ``data/ict-facekit/FaceXModel.tar.xz``; facereg never writes there.
"""

from __future__ import annotations

import os
from pathlib import Path

#: The repository root when facereg runs from a source checkout (src/facereg/paths.py -> repo).
_REPO = Path(__file__).resolve().parents[2]


def cache_dir() -> Path:
    """Folder for derived data: ``$FACEREG_CACHE`` if set, else ``~/.cache/facereg``.

    The folder is not created here; writers create the sub-folders they need.
    """
    value = os.environ.get("FACEREG_CACHE")
    return Path(value).expanduser() if value else Path.home() / ".cache" / "facereg"


def shared_dir() -> Path:
    """Folder with the shared input data.

    ``$FACEREG_SHARED`` if set (returned even when it does not exist, so the caller's "missing file"
    message names the folder the user asked for); otherwise the first existing of
    ``<repository>/../shared`` (derived from this file's location, for source checkouts) and
    ``<cwd>/../shared``; when neither exists, the first of them.
    """
    value = os.environ.get("FACEREG_SHARED")
    if value:
        return Path(value).expanduser()
    candidates = [_REPO.parent / "shared", Path.cwd().parent / "shared"]
    for candidate in candidates:
        if candidate.is_dir():
            return candidate
    return candidates[0]
