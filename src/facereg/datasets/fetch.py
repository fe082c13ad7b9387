"""Fetch the shared data sets from their upstream projects: pinned URLs, sha256, resumable.

On a machine without ``../shared`` (see :func:`facereg.paths.shared_dir`), ``facereg data ict`` and
``facereg data fap-samples`` put the same files into the cache (``<cache>/ict-facekit``,
``<cache>/mpeg4-fap-samples``), laid out as in ``../shared/data``:

* ICT-FaceKit: the ``FaceXModel/`` files of github.com/ICT-VGL/ICT-FaceKit at commit
  :data:`ICT_COMMIT` (MIT licence), about 400 MB; :func:`facereg.models.ict.load_ict` reads the
  folder as a clone;
* MPEG-4 FAP samples: 20 small files from Xface, VREng and Greta at pinned commits (see
  ``../shared/data/mpeg4-fap-samples/SOURCES.md`` for origin and licences).

Each file is pinned by URL, size and sha256 (``facereg/data/fetch_*.json``). A download goes to
``<file>.part`` and continues from there on the next run (HTTP Range); it is checked against its
sha256 before it is renamed into place, and a file already in place with the right size is not
fetched again. ``from_path`` takes the files from a local folder instead (a copy of the shared
data, a USB stick), checked the same way; ``mirror`` fetches ``<mirror>/<path>`` instead of the
upstream URLs (the same layout as the destination).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import urllib.error
import urllib.request
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Callable

from facereg.errors import DatasetError
from facereg.paths import cache_dir

#: Seconds to wait for a server before calling it unreachable.
TIMEOUT_S = 30
_BLOCK = 1 << 16


@dataclass(frozen=True)
class RemoteFile:
    """One pinned file: where it goes (relative path), where it comes from, its size and sha256."""

    path: str
    url: str
    size: int
    sha256: str


@dataclass(frozen=True)
class DataSet:
    name: str              # the command: `facereg data <name>`
    folder: str            # under the cache
    files: tuple[RemoteFile, ...]
    about: str


def data_set(name: str) -> DataSet:
    """The pinned file list of 'ict' or 'fap-samples' (``facereg/data/fetch_<name>.json``)."""
    resource = resources.files("facereg") / "data" / f"fetch_{name.replace('-', '_')}.json"
    spec = json.loads(resource.read_text(encoding="utf-8"))
    files = tuple(RemoteFile(f["path"], f.get("url") or spec["url"].format(path=f["path"]), int(f["size"]),
                             f["sha256"]) for f in spec["files"])
    return DataSet(name, spec["folder"], files, spec["about"])


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _in_place(path: Path, item: RemoteFile) -> bool:
    return path.is_file() and path.stat().st_size == item.size


def fetch_data(name: str, *, dest: Path | str | None = None, from_path: Path | str | None = None,
               mirror: str | None = None, force: bool = False,
               progress: Callable[[int, int], None] | None = None) -> Path:
    """Make the data set `name` ('ict', 'fap-samples') complete in `dest` and return `dest`.

    Parameters
    ----------
    dest : path, optional
        Destination folder (default ``<cache>/<data set folder>``).
    from_path : path, optional
        A local folder holding the files (same layout, e.g. ``../shared/data/mpeg4-fap-samples``).
    mirror : str, optional
        Base URL serving the files in the destination's layout, instead of the upstream URLs.
    force : bool
        Fetch (or copy) every file again.
    progress : callable(done_bytes, total_bytes), optional
        Called as bytes arrive.

    Raises
    ------
    DatasetError
        Unreachable server (offline), a file missing under `from_path`, a checksum mismatch.
    """
    spec = data_set(name)
    dest = Path(dest) if dest is not None else cache_dir() / spec.folder
    dest.mkdir(parents=True, exist_ok=True)
    total = sum(f.size for f in spec.files)
    done = 0
    for item in spec.files:
        target = dest / item.path
        if not force and _in_place(target, item):
            done += item.size
            if progress:
                progress(done, total)
            continue
        target.parent.mkdir(parents=True, exist_ok=True)
        partial = target.with_name(target.name + ".part")
        if force:
            partial.unlink(missing_ok=True)
        if from_path is not None:
            source = Path(from_path) / item.path
            if not source.is_file():
                raise DatasetError(f"no {item.path} there; give the folder that holds {spec.about}", path=from_path)
            shutil.copyfile(source, partial)
        else:
            url = f"{mirror.rstrip('/')}/{item.path}" if mirror else item.url
            _download(url, partial, item, name=spec.name,
                      on_bytes=(lambda n, base=done: progress(base + n, total)) if progress else None)
        if partial.stat().st_size != item.size or _sha256(partial) != item.sha256:
            partial.unlink(missing_ok=True)
            where = f"--from {from_path}" if from_path is not None else (mirror or item.url)
            raise DatasetError(f"{item.path} from {where} is not the pinned file (size or sha256 differ); "
                               "it was removed: try again, or use another source")
        os.replace(partial, target)
        done += item.size
        if progress:
            progress(done, total)
    return dest


def _download(url: str, partial: Path, item: RemoteFile, *, name: str, on_bytes) -> None:
    """`url` into `partial`, continuing a partial file with a Range request."""
    start = partial.stat().st_size if partial.is_file() else 0
    if start > item.size:
        partial.unlink()
        start = 0
    if start == item.size:
        return
    request = urllib.request.Request(url, headers={"User-Agent": "facereg", **({"Range": f"bytes={start}-"}
                                                                              if start else {})})
    try:
        with urllib.request.urlopen(request, timeout=TIMEOUT_S) as response:
            if start and response.status != 206:     # the server ignored the range: start over
                start = 0
            with open(partial, "ab" if start else "wb") as handle:
                received = start
                while True:
                    block = response.read(_BLOCK)
                    if not block:
                        break
                    handle.write(block)
                    received += len(block)
                    if on_bytes:
                        on_bytes(received)
    except urllib.error.HTTPError as exc:
        raise DatasetError(f"{url}: the server answered {exc.code} {exc.reason}; the file may have moved: "
                           f"fetch it by hand and run `facereg data {name} --from PATH`") from None
    except (urllib.error.URLError, OSError, TimeoutError) as exc:
        reason = getattr(exc, "reason", exc)
        raise DatasetError(f"{url}: cannot download ({reason}); offline? Run the same command again later to "
                           f"resume, or copy the files from a machine that has them: `facereg data {name} "
                           "--from PATH`") from None


__all__ = ["RemoteFile", "DataSet", "data_set", "fetch_data"]
