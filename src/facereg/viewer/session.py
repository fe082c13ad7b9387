"""Build a correction session from files (what `facereg correct` calls)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from facereg.errors import InputFileError
from facereg.io import load_mesh
from facereg.io.landmarks import Landmarks, read_landmarks_on
from facereg.landmarks.match import match_landmarks
from facereg.viewer.outputs import check_output_path
from facereg.viewer.server import CorrectionSession


def corrected_path(landmarks_path: Path) -> Path:
    """Default output: ``STEM.corrected.json`` beside the input (inputs are never overwritten)."""
    return landmarks_path.with_name(f"{landmarks_path.stem}.corrected.json")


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
