"""Build a correction session from files (what `facereg correct` calls)."""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

import numpy as np

from facereg.errors import InputFileError
from facereg.io import load_mesh
from facereg.io.landmarks import LANDMARK_SUFFIXES, Landmarks, read_landmarks_on
from facereg.landmarks.match import match_landmarks
from facereg.viewer.server import CorrectionSession


def corrected_path(landmarks_path: Path) -> Path:
    """Default output: ``STEM.corrected.json`` beside the input (inputs are never overwritten)."""
    return landmarks_path.with_name(f"{landmarks_path.stem}.corrected.json")


def _same_file(a: Path, b: Path) -> bool:
    if a.resolve() == b.resolve():
        return True
    try:
        return a.exists() and b.exists() and a.samefile(b)   # hard links
    except OSError:
        return False


def check_output_path(out_path: Path, inputs: dict[str, Path | None]) -> None:
    """InputFileError when Save could not write `out_path` or would overwrite one of the `inputs`.

    `inputs` maps a description ("the scan", "the model's landmarks", ...) to its path; the mesh's
    landmark suffix keeps it off the mesh's material and texture files.
    """
    if out_path.suffix.lower() not in LANDMARK_SUFFIXES:
        raise InputFileError(f"Save writes landmarks; give -o a {', '.join(LANDMARK_SUFFIXES)} name",
                             path=out_path)
    if out_path.is_dir():
        raise InputFileError("is a folder; give -o a landmark file name", path=out_path)
    if not out_path.parent.is_dir():
        raise InputFileError(f"folder {out_path.parent} does not exist; create it or pass another -o",
                             path=out_path)
    if not os.access(out_path.parent, os.W_OK):
        raise InputFileError(f"folder {out_path.parent} is not writable; pass another -o", path=out_path)
    for what, path in inputs.items():
        if path is not None and _same_file(out_path, Path(path)):
            raise InputFileError(f"is {what}, an input: Save must not overwrite it; pass another -o",
                                 path=out_path)


def open_session(mesh_path: Path | str, landmarks_path: Path | str, *, out_path: Path | str | None = None,
                 model_path: Path | str | None = None, model_landmarks_path: Path | str | None = None,
                 unit: str | None = None) -> CorrectionSession:
    """A CorrectionSession for a scan and its landmarks; with a model, "Re-run matching" is enabled.

    The re-matching calls :func:`facereg.landmarks.match.match_landmarks` with the pinned landmarks,
    so they keep their positions and the rest are matched around them.
    """
    mesh_path, landmarks_path = Path(mesh_path), Path(landmarks_path)
    out_path = Path(out_path) if out_path is not None else corrected_path(landmarks_path)
    if (model_path is None) != (model_landmarks_path is None):
        raise InputFileError("re-matching needs both --model and --model-landmarks",
                             path=model_path or model_landmarks_path)
    inputs = {"the scan": mesh_path, "the input landmarks": landmarks_path, "the model": model_path,
              "the model's landmarks": model_landmarks_path}
    check_output_path(out_path, inputs)          # before the slow loading: fail fast
    mesh = load_mesh(mesh_path, unit=unit)
    landmarks = read_landmarks_on(landmarks_path, mesh)
    rematch = None
    if model_path is not None:
        model = load_mesh(model_path)
        model_landmarks = read_landmarks_on(model_landmarks_path, model)

        def rematch(current: Landmarks) -> Landmarks:
            pinned = None
            if current.pinned.any():
                names = [n for n, p in zip(current.names, current.pinned) if p]
                pinned = replace(current.subset(names), pinned=np.ones(len(names), dtype=bool))
            result = match_landmarks(model, model_landmarks, mesh, pinned=pinned).landmarks
            reordered = result.subset(current.names)
            return replace(reordered, scheme=current.scheme, pinned=reordered.pinned | current.pinned)

    return CorrectionSession(mesh, landmarks, out_path=out_path, rematch=rematch)
