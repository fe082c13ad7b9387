"""Build a correction session from files (what `facereg correct` calls)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from facereg.errors import InputFileError
from facereg.io import load_mesh
from facereg.io.landmarks import Landmarks, read_landmarks, read_landmarks_on
from facereg.landmarks.match import keep_better, match_landmarks
from facereg.mesh import FaceMesh
from facereg.viewer.outputs import check_output_path
from facereg.viewer.server import CorrectionSession


def corrected_path(landmarks_path: Path) -> Path:
    """Default output: ``STEM.corrected.json`` beside the input (inputs are never overwritten)."""
    return landmarks_path.with_name(f"{landmarks_path.stem}.corrected.json")


def open_session(mesh_path: Path | str, landmarks_path: Path | str, *, out_path: Path | str | None = None,
                 model_path: Path | str | None = None, model_landmarks_path: Path | str | None = None,
                 unit: str | None = None, preview_path: Path | str | None = None) -> CorrectionSession:
    """A CorrectionSession for a scan and its landmarks; with a model, "Re-run matching" is enabled
    and the model is shown beside the scan; with `preview_path` (a GLB with morph targets, e.g. the
    scan's registration exported by ``facereg export``) that mesh is shown beside it with weight sliders.

    The re-matching is :func:`rematch_function`.
    """
    mesh_path, landmarks_path = Path(mesh_path), Path(landmarks_path)
    out_path = Path(out_path) if out_path is not None else corrected_path(landmarks_path)
    if (model_path is None) != (model_landmarks_path is None):
        raise InputFileError("re-matching needs both --model and --model-landmarks",
                             path=model_path or model_landmarks_path)
    inputs = {"the scan": mesh_path, "the input landmarks": landmarks_path, "the model": model_path,
              "the model's landmarks": model_landmarks_path, "the preview": preview_path}
    check_output_path(out_path, inputs)          # before the slow loading: fail fast
    preview = None
    if preview_path is not None:
        from facereg.export.gltf import read_glb_morphs

        preview_path = Path(preview_path)
        if preview_path.suffix.lower() != ".glb":
            raise InputFileError("--preview takes a .glb (e.g. from facereg export)", path=preview_path)
        preview = read_glb_morphs(preview_path)
    mesh = load_mesh(mesh_path, unit=unit)
    landmarks = read_landmarks_on(landmarks_path, mesh)
    rematch = model = model_landmarks = None
    if model_path is not None:
        model = load_mesh(model_path)
        model_landmarks = read_landmarks_on(model_landmarks_path, model)

        rematch = rematch_function(model, model_landmarks, mesh)

    return CorrectionSession(mesh, landmarks, out_path=out_path, rematch=rematch,
                             model=None if model is None else (model, model_landmarks), preview=preview,
                             preview_name="preview.glb" if preview_path is None else preview_path.name)


def rematch_function(model: FaceMesh, model_landmarks: Landmarks, mesh: FaceMesh):
    """The correction session's re-run: Landmarks on `mesh` (pinned flags set) -> new Landmarks.

    :func:`facereg.landmarks.match.match_landmarks` runs with the pinned landmarks kept exactly;
    each unpinned landmark then takes the new position only where it scores lower than its current
    one under the new run's own cost (:func:`facereg.landmarks.match.keep_better`: same terms, same
    pins, same neighbours), else keeps its current position bit for bit. The costs stored from the
    earlier run are not comparable (other pins, another deformed model). The result's extras
    ``cost`` and ``previous_cost`` are those two scores (equal where the landmark stays), which
    :meth:`facereg.viewer.server.CorrectionSession.rematch` compares.
    """
    names = tuple(model_landmarks.names)

    def rematch(current: Landmarks) -> Landmarks:
        pinned = None
        if current.pinned.any():
            pinned_names = [n for n, p in zip(current.names, current.pinned) if p]
            pinned = replace(current.subset(pinned_names), pinned=np.ones(len(pinned_names), dtype=bool))
        result = match_landmarks(model, model_landmarks, mesh, pinned=pinned)
        # The model's landmarks the session lacks are context only: at the new run's positions.
        previous = result.landmarks.positions.copy()
        movable = np.zeros(len(names), dtype=bool)
        index = [names.index(n) for n in current.names]
        placed = np.isfinite(current.positions).all(axis=1)
        previous[np.asarray(index)[placed]] = current.positions[placed]
        movable[np.asarray(index)[placed & ~current.pinned]] = True
        merged = keep_better(result, previous, movable=movable)
        extras = {**result.landmarks.extras, "cost": np.where(merged.moved, merged.cost, merged.previous_cost),
                  "previous_cost": merged.previous_cost}
        out = replace(result.landmarks, positions=merged.positions, extras=extras)
        reordered = out.subset(current.names)
        kept = ~merged.moved[index]
        return replace(reordered, scheme=current.scheme, pinned=reordered.pinned | current.pinned,
                       vertex_index=np.where(kept, current.vertex_index, reordered.vertex_index))

    return rematch


def template_names(*, scheme: str | None = None, names_path: Path | str | None = None) -> tuple[str, tuple[str, ...]]:
    """(scheme, names) of the points to mark: a scheme ('ibug68', 'facereg48') or a file of names.

    The file is a JSON list of names, or any landmark file (.json, .pp, .ljson) whose names are
    taken (its positions are ignored).
    """
    import json

    from facereg.schemes import SCHEMES

    if (scheme is None) == (names_path is None):
        raise InputFileError("give either --scheme or --names", path=names_path)
    if scheme is not None:
        if scheme not in SCHEMES:
            raise InputFileError(f"unknown --scheme {scheme!r}; use one of {', '.join(SCHEMES)} or --names FILE")
        return scheme, SCHEMES[scheme].names
    names_path = Path(names_path)
    if names_path.suffix.lower() == ".json" and names_path.is_file():
        try:
            data = json.loads(names_path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputFileError(f"not valid JSON ({exc}); give a JSON list of names or a landmark file",
                                 path=names_path) from None
        if isinstance(data, list):
            if not data or not all(isinstance(n, str) and n.strip() for n in data):
                raise InputFileError("a names file must be a non-empty JSON list of non-empty strings",
                                     path=names_path)
            if len(set(data)) != len(data):
                raise InputFileError("names must be unique", path=names_path)
            return "custom", tuple(n.strip() for n in data)
    landmarks = read_landmarks(names_path, unit="mm")     # the unit is irrelevant: only names are used
    return landmarks.scheme, landmarks.names


def open_mark_session(mesh_path: Path | str, out_path: Path | str, *, scheme: str | None = None,
                      names_path: Path | str | None = None, unit: str | None = None) -> CorrectionSession:
    """A session to mark the points of a template on a mesh from scratch (what `facereg mark` calls).

    When `out_path` already holds landmarks with the same names on this mesh, they are the starting
    point (a second run continues the annotation instead of replacing it).
    """
    mesh_path, out_path = Path(mesh_path), Path(out_path)
    check_output_path(out_path, {"the mesh": mesh_path, "the names file": names_path})
    scheme_name, names = template_names(scheme=scheme, names_path=names_path)
    mesh = load_mesh(mesh_path, unit=unit)
    if out_path.exists():
        landmarks = read_landmarks_on(out_path, mesh)
        if landmarks.names != names:
            raise InputFileError("already holds other points than the template; pass another -o",
                                 path=out_path)
    else:
        k = len(names)
        landmarks = Landmarks(scheme_name, names, np.full((k, 3), np.nan), vertex_index=np.full(k, -1))
    return CorrectionSession(mesh, landmarks, out_path=out_path, mode="mark")
