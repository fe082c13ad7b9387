"""Where the tool may write: never over one of its inputs (light: no matcher imports)."""

from __future__ import annotations

import os
from pathlib import Path

from facereg.errors import InputFileError
from facereg.io.landmarks import LANDMARK_SUFFIXES


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and a.samefile(b)   # hard links
    except OSError:
        return False


def check_output_path(out_path: Path, inputs: dict[str, Path | None], *, option: str = "-o") -> None:
    """InputFileError when landmarks could not be written to `out_path` or would overwrite an input.

    `inputs` maps a description ("the scan", "the model's landmarks", ...) to its path (None: not
    given); the landmark suffix required keeps `out_path` off the mesh's material and texture files.
    `option` names, in the messages, what the user passes to choose another path.
    """
    out_path = Path(out_path)
    if out_path.suffix.lower() not in LANDMARK_SUFFIXES:
        raise InputFileError(f"not a landmark file name; give {option} a {', '.join(LANDMARK_SUFFIXES)} name",
                             path=out_path)
    if out_path.is_dir():
        raise InputFileError(f"is a folder; give {option} a landmark file name", path=out_path)
    if not out_path.parent.is_dir():
        raise InputFileError(f"folder {out_path.parent} does not exist; create it or pass another {option}",
                             path=out_path)
    if not os.access(out_path.parent, os.W_OK):
        raise InputFileError(f"folder {out_path.parent} is not writable; pass another {option}", path=out_path)
    for what, path in inputs.items():
        if path is not None and _same_file(out_path, Path(path)):
            raise InputFileError(f"is {what}, an input: it must not be overwritten; pass another {option}",
                                 path=out_path)
