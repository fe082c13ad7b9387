"""The output rule, in one place: where a command may write, and how a set of files is committed.

Every command that writes calls :func:`claim_output` before it computes anything, then writes through
:func:`staged_output`. The rule:

* never write to a path that is one of the command's inputs (or a file an input mesh uses: its
  ``.mtl``, texture, ``.reg.npz`` sidecar, landmark files beside it), compared by identity
  (``os.path.samefile``: symlinks, hard links, case-insensitive file systems);
* never write inside an input dataset folder, nor into a folder that holds an input;
* never write over a folder of another kind (a file over a folder, a synthetic database over a
  registered dataset, anything inside another command's output folder);
* an existing output is replaced only when it is this command's own earlier output (named by the
  marker file ``.facereg-output.json``), else the command exits 2 naming ``--overwrite``. A folder
  that is not this command's output is never replaced, even with ``--overwrite``.

Commit: the files are written into a temporary folder ``.facereg-tmp-<pid>-...`` beside the target
and then renamed into place (a folder output is swapped in with one ``renameat2(RENAME_EXCHANGE)``
on Linux), so a killed run leaves the old set or the new set. Leftovers of a killed run (their pid is
dead) are removed, or their interrupted commit is finished, by the next run writing there.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from facereg.errors import DatasetError
from facereg.io.atomic import TEMP_PREFIX, temp_name

MARKER = ".facereg-output.json"
_JOURNAL = ".facereg-commit.json"
#: Files an input mesh uses beside it (same stem).
_COMPANION_SUFFIXES = (".mtl", ".png", ".jpg", ".jpeg", ".reg.npz", ".landmarks.json", ".ljson", ".pp")
#: Dataset folders recognised by their manifest (written before marker files existed).
_MANIFEST_KINDS = {"facereg.synthetic-scans": "data synth", "facereg.registered": "register-dataset"}


class OutputError(DatasetError):
    """An output path breaks the output rule (an input, another kind of folder, not our own output).

    A DatasetError: most often an output folder that is (or is inside) another dataset.
    """


# ----- identity of paths ------------------------------------------------------------------------
def _real(path: Path) -> Path:
    return Path(os.path.normcase(os.path.realpath(os.path.expanduser(path))))


def _same(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return _real(a) == _real(b)


def _inside(path: Path, folder: Path) -> bool:
    """`path` is `folder` or below it (resolved)."""
    path, folder = _real(path), _real(folder)
    return path == folder or folder in path.parents


def input_files(paths: Iterable[Path | str | None]) -> list[Path]:
    """The given input files and the files each input mesh uses beside it (existing ones)."""
    files: list[Path] = []
    for item in paths:
        if item is None:
            continue
        path = Path(item)
        if not path.exists():
            continue
        files.append(path)
        if path.is_dir():
            continue
        stem = path.name.split(".")[0] if path.name.endswith(".reg.npz") else path.stem
        for suffix in _COMPANION_SUFFIXES:
            companion = path.with_name(stem + suffix)
            if companion.exists() and companion not in files:
                files.append(companion)
        if path.suffix.lower() != ".obj":
            continue
        for mtl in (path.with_suffix(".mtl"), path.with_name(path.name + ".mtl")):
            if not mtl.is_file() or mtl.stat().st_size > 1_000_000:
                continue
            files.append(mtl)
            for line in mtl.read_text(errors="replace").splitlines():
                words = line.split()
                if len(words) >= 2 and words[0].lower().startswith("map_"):
                    texture = mtl.parent / words[-1]
                    if texture.exists():
                        files.append(texture)
    return files


# ----- what a folder is -------------------------------------------------------------------------
def _read_marker(folder: Path) -> dict | None:
    try:
        marker = json.loads((folder / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return marker if isinstance(marker, dict) else None


def folder_kind(folder: Path) -> str | None:
    """The command whose output folder `folder` is (marker, or a dataset manifest), else None."""
    marker = _read_marker(folder)
    if marker and marker.get("kind") == "folder":
        return str(marker.get("command"))
    try:
        manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return _MANIFEST_KINDS.get(manifest.get("format")) if isinstance(manifest, dict) else None


def _own_files(folder: Path, command: str) -> dict[str, list[str]]:
    """{main file: its files} of the file outputs `command` wrote in `folder` (marker)."""
    marker = _read_marker(folder)
    if not marker or marker.get("kind") != "files":
        return {}
    entries = marker.get("outputs", {})
    return {name: list(entry.get("files", [])) for name, entry in entries.items()
            if isinstance(entry, dict) and entry.get("command") == command}


# ----- stale leftovers ----------------------------------------------------------------------------
def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(folder: Path) -> None:
    """Remove the temporary files of killed runs in `folder`, finishing a commit they had started."""
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return
    for entry in entries:
        if not entry.name.startswith(TEMP_PREFIX):
            continue
        pid_text = entry.name[len(TEMP_PREFIX):].split("-", 1)[0]
        if not pid_text.isdigit() or _pid_alive(int(pid_text)):
            continue
        path = Path(entry.path)
        with contextlib.suppress(OSError):
            if entry.is_dir(follow_symlinks=False):
                journal = path / _JOURNAL
                if journal.is_file():
                    _finish_commit(path, json.loads(journal.read_text(encoding="utf-8")))
                elif entry.name.endswith("-old") and not (folder / _old_target(entry.name)).exists():
                    os.rename(path, folder / _old_target(entry.name))   # swap interrupted: put the old back
                    continue
                shutil.rmtree(path, ignore_errors=True)
            else:
                path.unlink()


def _old_target(name: str) -> str:
    # ".facereg-tmp-<pid>-<target>-old" -> "<target>"
    return name[len(TEMP_PREFIX):].split("-", 1)[1][:-len("-old")]


# ----- the rule ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class OutputTarget:
    """An output path that passed the rule; write it with :func:`staged_output`."""

    path: Path
    command: str
    folder: bool
    inputs: tuple[Path, ...]
    datasets: tuple[Path, ...]
    overwrite: bool


def claim_output(path: Path | str, *, command: str, inputs: Iterable[Path | str | None] = (),
                 datasets: Iterable[Path | str | None] = (), folder: bool = False,
                 overwrite: bool = False) -> OutputTarget:
    """Check that `command` may write `path` (see the module docstring); raise OutputError if not.

    Parameters
    ----------
    path : path
        The output file (with its companions beside it) or, with ``folder=True``, the output folder.
    command : str
        The command's name as the user types it (``"register"``, ``"data synth"``).
    inputs : paths
        Input files; the files an input mesh uses beside it are protected too.
    datasets : paths
        Input folders: nothing is written inside them.
    overwrite : bool
        Replace an existing file that is not this command's own earlier output.
    """
    path = Path(path).expanduser()
    files = tuple(input_files(inputs))
    folders = tuple(Path(d) for d in datasets if d is not None)
    if path.parent.is_dir():
        clean_stale(path.parent)
    for dataset in folders:
        if dataset.exists() and _inside(path, dataset):
            raise OutputError(f"is inside the input folder {dataset}; write the output outside it", path=path)
    for item in files + folders:
        if path.exists() and _same(path, item):
            what = 'an input folder' if item in folders else 'an input of this command or a file an input uses'
            raise OutputError(f"is {what}; write the output elsewhere", path=path)
        if folder and item.exists() and _inside(item, path):
            raise OutputError(f"holds an input of this command ({item}); write the output elsewhere", path=path)
    for ancestor in _real(path).parents:
        kind = folder_kind(ancestor)
        if kind is not None:
            raise OutputError(f"is inside {ancestor}, an output folder of `facereg {kind}`; write the "
                              "output outside it", path=path)
    target = OutputTarget(path, command, folder, files, folders, overwrite)
    if folder:
        _check_folder(target)
    else:
        _check_file(target, path)
    return target


def _check_folder(target: OutputTarget) -> None:
    path = target.path
    if not path.exists() and not path.is_symlink():
        return
    if not path.is_dir():
        raise OutputError("exists and is not a folder; give a new or empty folder", path=path)
    kind = folder_kind(path)
    if kind == target.command:
        return
    if kind is not None:
        raise OutputError(f"is an output folder of `facereg {kind}`, not of `facereg {target.command}`; "
                          "give a new or empty folder", path=path)
    if any(not name.startswith(TEMP_PREFIX) for name in os.listdir(path)):
        raise OutputError(f"exists and is not an earlier output of `facereg {target.command}`; give a new or "
                          "empty folder (--overwrite replaces only this command's own folders)", path=path)


def _check_file(target: OutputTarget, dest: Path, own: dict[str, list[str]] | None = None) -> None:
    if dest.is_dir():
        raise OutputError("is a folder; give a file path", path=dest)
    for item in target.inputs:
        if dest.exists() and _same(dest, item):
            raise OutputError(f"would overwrite {item}, an input of this command; write the output elsewhere",
                              path=dest)
    if not dest.exists() or target.overwrite:
        return
    own = own if own is not None else _own_files(dest.parent, target.command)
    if any(dest.name in names for names in own.values()):
        return
    raise OutputError(f"exists and was not written by `facereg {target.command}`; pass --overwrite to "
                      "replace it, or choose another path", path=dest)


# ----- committing ------------------------------------------------------------------------------
@contextlib.contextmanager
def staged_output(target: OutputTarget) -> Iterator[Path]:
    """Yield the path to write (inside a temporary folder beside the target); commit on success.

    For a file output, every file written beside the yielded path (``.mtl``, ``.png``, sidecar) is
    part of the set; the previous set of the same name is replaced as a whole. For a folder output
    the yielded path is the new folder. On an error or interruption nothing of the target changes.
    """
    parent = target.path.parent
    parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=temp_name(""), suffix=f"-{target.path.name}", dir=parent))
    try:
        yield stage if target.folder else stage / target.path.name
        _test_pause()
        if target.folder:
            _commit_folder(target, stage)
        else:
            _commit_files(target, stage)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def _test_pause() -> None:
    """Tests kill a run here: ``FACEREG_TEST_PAUSE_BEFORE_COMMIT=<seconds>`` waits with everything staged."""
    seconds = os.environ.get("FACEREG_TEST_PAUSE_BEFORE_COMMIT")
    if seconds:
        sys.stderr.write("staged, pausing before commit\n")
        sys.stderr.flush()
        time.sleep(float(seconds))


def _write_marker(folder: Path, marker: dict) -> None:
    data = (json.dumps(marker, indent=1, sort_keys=True) + "\n").encode("utf-8")
    tmp = folder / temp_name(MARKER)
    tmp.write_bytes(data)
    os.replace(tmp, folder / MARKER)


def _commit_files(target: OutputTarget, stage: Path) -> None:
    parent = target.path.parent
    names = sorted(name for name in os.listdir(stage) if not name.startswith("."))
    if target.path.name not in names:
        raise RuntimeError(f"the writer did not write {target.path.name}")
    own = _own_files(parent, target.command)
    for name in names:
        _check_file(target, parent / name, own)
    previous = own.get(target.path.name, [])
    plan = {"moves": names, "remove": [n for n in previous if n not in names],
            "main": target.path.name, "command": target.command}
    (stage / _JOURNAL).write_text(json.dumps(plan), encoding="utf-8")
    _finish_commit(stage, plan)
    shutil.rmtree(stage, ignore_errors=True)


def _finish_commit(stage: Path, plan: dict) -> None:
    """Move the staged files into place, drop the rest of the previous set, record the set."""
    parent = stage.parent
    for name in plan["moves"]:
        if (stage / name).exists():
            os.replace(stage / name, parent / name)
    for name in plan["remove"]:
        with contextlib.suppress(FileNotFoundError):
            (parent / name).unlink()
    marker = _read_marker(parent)
    if not marker or marker.get("kind") != "files":
        marker = {"format": "facereg.outputs", "kind": "files", "outputs": {}}
    outputs = marker.setdefault("outputs", {})
    for name in list(outputs):   # a file now belongs to this set only
        entry = outputs[name]
        if name != plan["main"] and isinstance(entry, dict):
            entry["files"] = [f for f in entry.get("files", []) if f not in plan["moves"]]
            if name in plan["moves"] or not entry["files"]:
                del outputs[name]
    outputs[plan["main"]] = {"command": plan["command"], "files": plan["moves"]}
    _write_marker(parent, marker)


def _commit_folder(target: OutputTarget, stage: Path) -> None:
    files = sorted(str(p.relative_to(stage)) for p in stage.rglob("*") if p.is_file())
    _write_marker(stage, {"format": "facereg.outputs", "kind": "folder", "command": target.command,
                          "files": files})
    dest = target.path
    if not dest.exists():
        os.rename(stage, dest)
        return
    _check_folder(target)   # still ours (another run may have written it meanwhile)
    if _exchange(stage, dest):
        shutil.rmtree(stage, ignore_errors=True)   # now the previous set
        return
    old = dest.parent / (temp_name(dest.name) + "-old")
    os.rename(dest, old)
    os.rename(stage, dest)
    shutil.rmtree(old, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Swap two folders in one step (Linux renameat2 RENAME_EXCHANGE); False where unsupported."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    code = ctypes.get_errno()
    if code in (errno.EINVAL, errno.ENOSYS, errno.EPERM):
        return False
    raise OSError(code, os.strerror(code), str(b))


__all__ = ["claim_output", "staged_output", "OutputTarget", "OutputError", "clean_stale", "folder_kind",
           "input_files", "MARKER", "TEMP_PREFIX", "temp_name"]
