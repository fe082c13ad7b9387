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


#: Data sets that ``facereg data <name>`` fetches into the cache when ../shared is absent:
#: name -> (folder under ``shared_dir()/data`` and under the cache, what the shared copy is, what it is).
FETCHABLE = {"ict": ("ict-facekit", "FaceXModel.tar.xz", "the ICT-FaceKit face model"),
             "fap-samples": ("mpeg4-fap-samples", "", "the MPEG-4 .fap samples")}


def _fetched_complete(name: str, folder: Path) -> bool:
    """Every file pinned for `name` (``facereg/data/fetch_<name>.json``) is in `folder`, with its size.

    A download is renamed into place only once its sha256 is checked, so a file of the right size is
    the pinned file; a fetch stopped half-way leaves some files missing.
    """
    import json
    from importlib import resources

    spec = resources.files("facereg") / "data" / f"fetch_{name.replace('-', '_')}.json"
    files = json.loads(spec.read_text(encoding="utf-8"))["files"]
    for item in files:
        path = folder / item["path"]
        if not path.is_file() or path.stat().st_size != int(item["size"]):
            return False
    return True


def find_data(name: str) -> Path | None:
    """Where the data set `name` ('ict', 'fap-samples') is on this machine, or None.

    The shared copy first (``shared_dir()/data/ict-facekit/FaceXModel.tar.xz``,
    ``shared_dir()/data/mpeg4-fap-samples``), else the copy ``facereg data <name>`` fetched into
    ``cache_dir()/<folder>`` when it is complete (for 'ict' the ``FaceXModel/`` files of a clone:
    :func:`facereg.models.ict.load_ict` reads either). The library's defaults, ``make demo`` and the
    test fixtures all look here.
    """
    folder, shared_file, _ = FETCHABLE[name]
    shared = shared_dir() / "data" / folder / shared_file if shared_file else shared_dir() / "data" / folder
    if shared.is_file() if shared_file else shared.is_dir():
        return shared
    fetched = cache_dir() / folder
    return fetched if fetched.is_dir() and _fetched_complete(name, fetched) else None


def missing_data_hint(name: str) -> str:
    """What to do when :func:`find_data` found nothing: the shared path looked at and the command."""
    folder, shared_file, about = FETCHABLE[name]
    shared = shared_dir() / "data" / folder / shared_file if shared_file else shared_dir() / "data" / folder
    return (f"needs {about}: neither {shared} nor a complete {cache_dir() / folder} is there; run "
            f"`facereg data {name}` to fetch it (or `facereg data {name} --from PATH` from a copy)")
