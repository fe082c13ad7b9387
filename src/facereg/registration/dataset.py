"""Registered datasets: every scan of a scan database resampled in one shared topology.

Input: a scan folder laid out as the synthetic database (``facereg.datasets.synth``) writes it,
``DIR/<subject>/<expression>.obj`` with ``<expression>.landmarks.json`` beside it. The folder is
read directly (this layer sits below ``facereg.datasets``).

Output folder::

    OUT/manifest.json                 base, levels, landmark source, per-scan statistics
    OUT/topology.npz                  faces and the Topology arrays (shared by every scan)
    OUT/<subject>/<expr>.npy          (n, 3) float64 registered vertices, mm, scan frame
    OUT/<subject>/<expr>.reg.npz      sidecar: status flags, scan_face, scan_barycentric, uv, folds
    OUT/<subject>/<expr>.obj          (+ .mtl/.png) textured mesh in the shared topology, for users

Read it back with :func:`open_registered`.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import time
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from facereg.errors import DatasetError
from facereg.io.atomic import atomic_write_bytes, atomic_write_text
from facereg.io.outputs import claim_output, staged_output
from facereg.registration.base import BaseModel, load_base
from facereg.registration.subdivide import Registration, Topology, register, subdivide

FORMAT_NAME = "facereg.registered"
FORMAT_VERSION = 1
#: Expression order of the paper's database (neutral + Ekman's six).
EXPRESSIONS = ("neutral", "joy", "sadness", "surprise", "anger", "disgust", "fear")
SIDECAR_SUFFIX = ".reg.npz"


def _npz_bytes(**arrays) -> bytes:
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    return buffer.getvalue()


def sidecar_path(obj_path: Path | str) -> Path:
    """``face.obj`` -> ``face.reg.npz``."""
    path = Path(obj_path)
    return path.with_name(path.stem + SIDECAR_SUFFIX)


def save_registration(path: Path | str, registration: Registration, scan=None, *, uv_mode: str = "baked",
                      texture_size: int = 1024) -> list[Path]:
    """Write a registration as OBJ (shared vertex order, textured from `scan`) + sidecar.

    `uv_mode` and `texture_size` as in :meth:`Registration.to_mesh`; the sidecar keeps the UVs
    into the scan's own texture either way.

    The sidecar ``<stem>.reg.npz`` holds ``status`` (uint8 flags), ``scan_face``,
    ``scan_barycentric``, ``uv``, ``fold_mask``, ``base_name`` and ``levels``. Returns the files.
    """
    from concurrent.futures import ThreadPoolExecutor

    from facereg.io import save_mesh

    path = Path(path)
    side = sidecar_path(path) if path.suffix.lower() == ".obj" else path.with_suffix(SIDECAR_SUFFIX)
    # The sidecar is compressed while the texture is baked and the mesh written: zlib releases the
    # GIL, so on a free second core its ~65 ms CPU (a 17k-vertex registration) leave the wall time
    # (the same bytes; on a fully loaded machine the threads only take turns).
    # It is written after the mesh, as before, so a mesh that fails leaves no new sidecar.
    with ThreadPoolExecutor(max_workers=1) as pool:
        sidecar = pool.submit(_sidecar_bytes, registration)
        written = list(save_mesh(path, registration.to_mesh(scan, uv_mode=uv_mode, texture_size=texture_size)))
        atomic_write_bytes(side, sidecar.result())
    return written + [side]


def write_registered_scan(folder: Path, stem: str, registration: Registration, scan, *, write_obj: bool) -> None:
    """One scan of a registered dataset in `folder`: ``STEM.npy`` (n, 3) float64 mm vertices, and the
    textured ``STEM.obj`` (+ .mtl/.png/.reg.npz) or, without `write_obj`, the ``.reg.npz`` sidecar alone."""
    buffer = io.BytesIO()
    np.save(buffer, np.asarray(registration.vertices, dtype=np.float64))
    atomic_write_bytes(folder / f"{stem}.npy", buffer.getvalue())
    if write_obj:
        save_registration(folder / f"{stem}.obj", registration, scan)
    else:
        atomic_write_bytes(folder / f"{stem}{SIDECAR_SUFFIX}", _sidecar_bytes(registration))


def _sidecar_bytes(registration: Registration) -> bytes:
    uv = registration.uv if registration.uv is not None else np.zeros((0, 2))
    return _npz_bytes(status=registration.status, scan_face=registration.scan_face,
                      scan_barycentric=registration.scan_barycentric, uv=uv,
                      fold_mask=registration.fold_mask, base_name=np.str_(registration.topology.base_name),
                      levels=np.int64(registration.topology.levels))


# ----- reading scan folders ---------------------------------------------------------------------
def _expression_key(name: str):
    return (EXPRESSIONS.index(name), name) if name in EXPRESSIONS else (len(EXPRESSIONS), name)


def list_scans(dataset_dir: Path | str) -> list[tuple[str, str]]:
    """(subject, expression) pairs of a scan folder (``<subject>/<expr>.obj``), in a stable order."""
    root = Path(dataset_dir)
    if not root.is_dir():
        raise DatasetError("dataset folder not found; give a folder made by `facereg data synth`", path=root)
    scans = []
    for subject in sorted(p for p in root.iterdir() if p.is_dir()):
        expressions = sorted((p.stem for p in subject.glob("*.obj")), key=_expression_key)
        scans += [(subject.name, e) for e in expressions]
    if not scans:
        raise DatasetError("no scans found (expected <subject>/<expression>.obj)", path=root)
    return scans


def _landmark_path(dataset_dir: Path, subject: str, expression: str) -> Path:
    return dataset_dir / subject / f"{expression}.landmarks.json"


# ----- registering a dataset --------------------------------------------------------------------
def _register_one(task: dict) -> dict:
    """Worker: register one scan and write its files (top-level so it pickles)."""
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks

    started = time.perf_counter()
    dataset_dir, out_dir = Path(task["dataset_dir"]), Path(task["out_dir"])
    subject, expression = task["subject"], task["expression"]
    mesh = load_mesh(dataset_dir / subject / f"{expression}.obj", unit="mm")
    if task["landmarks"] == "truth" or task.get("is_model"):
        landmarks = read_landmarks(_landmark_path(dataset_dir, subject, expression), unit="mm")
    else:
        from facereg.errors import UntrustedResultError
        from facereg.landmarks.match import match_landmarks

        model_mesh = load_mesh(Path(task["model_scan"]), unit="mm")
        model_landmarks = read_landmarks(Path(task["model_landmarks"]), unit="mm")
        match = match_landmarks(model_mesh, model_landmarks, mesh)
        if not match.plausibility.plausible:
            # a dataset is registered whole (mean faces, transfer read every scan): one implausible
            # face stops it rather than entering it; `facereg batch` skips and lists such scans instead
            raise UntrustedResultError(
                f"{subject}/{expression}: no plausible face found by automatic landmarking "
                f"({match.plausibility.reason}); nothing written: give this scan a landmark file and use "
                "landmarks='truth', or run `facereg batch --landmarks auto`, which skips such scans and lists them",
                path=dataset_dir)
        landmarks = _visible_or_carried(match, mesh)
    landmark_time = time.perf_counter() - started
    registration = register(mesh, landmarks, base=task["base"], levels=task["levels"])
    folder = out_dir / subject
    folder.mkdir(parents=True, exist_ok=True)
    write_registered_scan(folder, expression, registration, mesh, write_obj=task["write_obj"])
    counts = registration.status_counts()
    return {"subject": subject, "expression": expression, "fold_count": registration.fold_count,
            "coverage": registration.coverage, "status_counts": counts,
            "landmark_time_s": round(landmark_time, 3),
            "time_s": round(time.perf_counter() - started, 3)}


def _visible_or_carried(match, mesh, *, off_scan_mm: float = 2.0):
    """The matched landmarks, except those the model's deformation carries off the scan.

    A landmark the scanner did not see (the far jaw contour of a turned head) has no scan point:
    the matcher still returns the best candidate on the surface, usually on the scan's border. Its
    carried (deformed model) position is the better estimate; it lies off the scan, so the
    registration flags it OUTSIDE instead of pinning a border point (which would make the face's
    side slide between scans).
    """
    carried = np.asarray(match.initial_positions, dtype=np.float64)
    off_scan = mesh.closest_points(carried).distance_mm > off_scan_mm
    if not off_scan.any():
        return match.landmarks
    positions = np.where(off_scan[:, None], carried, match.landmarks.positions)
    return match.landmarks.with_positions(positions)


def register_dataset(dataset_dir: Path | str, out_dir: Path | str, *, landmarks: str = "truth",
                     base: "str | Path | BaseModel" = "ibug68", levels: int = 4, workers: int | None = None,
                     write_obj: bool = True, progress: Callable[[int, int], None] | None = None,
                     model: tuple[str, str] | None = None, overwrite: bool = False) -> "RegisteredDataset":
    """Landmark (ground truth or automatic) and register every scan of a scan folder.

    Parameters
    ----------
    dataset_dir : path
        Scan folder (``<subject>/<expr>.obj`` + ``<expr>.landmarks.json``).
    out_dir : path
        Registered dataset folder to write (see module docstring).
    landmarks : {'truth', 'auto'}
        'truth' reads each scan's landmark file; 'auto' matches landmarks structurally
        (:func:`facereg.landmarks.match.match_landmarks`) from one model scan (default: the first
        subject's neutral, with its landmark file, as in the paper's model/input scheme).
    base : str or path
        Base model ('ibug68', 'facereg48' or a JSON file).
    levels : int
        Subdivision levels.
    workers : int, optional
        Worker processes (default: ``os.cpu_count()``; 1 runs in this process).
    write_obj : bool
        Also write a textured OBJ per scan.
    progress : callable(done, total), optional
        Called after each scan.
    model : (subject, expression), optional
        Model scan for ``landmarks='auto'``.
    overwrite : bool
        As in :func:`facereg.io.outputs.claim_output` (an earlier registered dataset in `out_dir`
        is replaced without it; the input folder, another kind of folder, never).

    The folder is written beside `out_dir` and swapped in when complete: an interrupted run leaves
    the previous dataset (or none) and a re-run starts afresh.
    """
    if landmarks not in ("truth", "auto"):
        raise ValueError(f"landmarks must be 'truth' or 'auto', got {landmarks!r}")
    dataset_dir, out_dir = Path(dataset_dir), Path(out_dir)
    scans = list_scans(dataset_dir)
    target = claim_output(out_dir, command="register-dataset", datasets=[dataset_dir], folder=True,
                          inputs=[base] if isinstance(base, (str, Path)) and Path(base).suffix else [],
                          overwrite=overwrite)
    base_model = load_base(base)
    topology = subdivide(base_model, levels)
    model = model or next(((s, e) for s, e in scans if e == "neutral"), scans[0])
    for subject, expression in scans if landmarks == "truth" else [model]:
        if not _landmark_path(dataset_dir, subject, expression).is_file():
            raise DatasetError(f"missing landmarks {subject}/{expression}.landmarks.json; use "
                               "--landmarks auto or regenerate the dataset", path=dataset_dir)
    with staged_output(target) as stage:
        _register_into(stage, dataset_dir, scans, topology=topology, base_model=base_model, levels=levels,
                       landmarks=landmarks, model=model, workers=workers, write_obj=write_obj, progress=progress)
    return open_registered(out_dir)


def _register_into(stage: Path, dataset_dir: Path, scans, *, topology, base_model, levels, landmarks, model,
                   workers, write_obj, progress) -> None:
    stage.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(stage / "topology.npz", _npz_bytes(**topology.arrays()))
    tasks = [{"dataset_dir": str(dataset_dir), "out_dir": str(stage), "subject": s, "expression": e,
              "landmarks": landmarks, "base": base_model,
              "levels": levels, "write_obj": write_obj, "is_model": (s, e) == tuple(model),
              "model_scan": str(dataset_dir / model[0] / f"{model[1]}.obj"),
              "model_landmarks": str(_landmark_path(dataset_dir, *model))} for s, e in scans]
    workers = max(1, min(workers or os.cpu_count() or 1, len(tasks)))
    records = []
    if workers == 1:
        for task in tasks:
            records.append(_register_one(task))
            if progress:
                progress(len(records), len(tasks))
    else:
        from facereg._pool import worker_pool   # multiprocessing: not imported by a one-scan register

        with worker_pool(workers) as pool:
            for record in pool.map(_register_one, tasks):
                records.append(record)
                if progress:
                    progress(len(records), len(tasks))
    manifest = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "base": base_model.name,
                "levels": int(levels), "vertex_count": topology.vertex_count,
                "face_count": int(len(topology.faces)), "landmarks": landmarks,
                "landmark_model": list(model) if landmarks == "auto" else None,
                "source": str(dataset_dir.resolve()),
                "subjects": sorted({s for s, _ in scans}),
                "expressions": sorted({e for _, e in scans}, key=_expression_key),
                "scans": records}
    atomic_write_text(stage / "manifest.json", json.dumps(manifest, indent=1) + "\n")


# ----- reading a registered dataset -------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RegisteredDataset:
    """A registered dataset folder (see module docstring); arrays are loaded on demand."""

    root: Path
    manifest: dict

    @property
    def subjects(self) -> tuple[str, ...]:
        return tuple(self.manifest["subjects"])

    @property
    def expressions(self) -> tuple[str, ...]:
        return tuple(self.manifest["expressions"])

    @property
    def scans(self) -> tuple[tuple[str, str], ...]:
        return tuple((r["subject"], r["expression"]) for r in self.manifest["scans"])

    @cached_property
    def topology(self) -> Topology:
        with np.load(self.root / "topology.npz") as arrays:
            return Topology.from_arrays(arrays)

    @property
    def faces(self) -> NDArray[np.int64]:
        return self.topology.faces

    def has(self, subject: str, expression: str) -> bool:
        return (self.root / subject / f"{expression}.npy").is_file()

    def vertices(self, subject: str, expression: str) -> NDArray[np.float64]:
        """(n, 3) registered vertices (mm) of one scan."""
        path = self.root / subject / f"{expression}.npy"
        if not path.is_file():
            raise DatasetError(f"no registration for {subject}/{expression}", path=self.root)
        try:
            vertices = np.load(path, allow_pickle=False)
        except (OSError, ValueError, EOFError) as exc:
            raise DatasetError(f"cannot read {subject}/{expression}.npy ({exc}); register the dataset again",
                               path=self.root) from None
        expected = (int(self.manifest.get("vertex_count", self.topology.vertex_count)), 3)
        if vertices.shape != expected or vertices.shape[0] != self.topology.vertex_count:
            raise DatasetError(f"{subject}/{expression}.npy has {vertices.shape} vertices but topology.npz and "
                               f"manifest.json have {self.topology.vertex_count}: the files are of different runs; "
                               "register the dataset again", path=self.root)
        if not np.isfinite(vertices).all():
            raise DatasetError(f"{subject}/{expression}.npy has NaN or infinite vertices; register the dataset "
                               "again", path=self.root)
        return vertices

    def sidecar(self, subject: str, expression: str) -> dict:
        """Status flags, scan_face, scan_barycentric, uv, fold_mask of one scan."""
        path = self.root / subject / f"{expression}{SIDECAR_SUFFIX}"
        if not path.is_file():
            raise DatasetError(f"no sidecar for {subject}/{expression}", path=self.root)
        with np.load(path) as arrays:
            return {key: arrays[key] for key in arrays.files}

    def status(self, subject: str, expression: str) -> NDArray[np.uint8]:
        return self.sidecar(subject, expression)["status"]

    def subject_expressions(self, subject: str) -> tuple[str, ...]:
        """Expressions registered for `subject` (database order); DatasetError for an unknown subject."""
        if subject not in self.subjects:
            raise DatasetError(f"no person {subject!r} in the registered dataset; it has "
                               f"{', '.join(self.subjects) or 'none'}", path=self.root)
        return tuple(e for e in self.expressions if self.has(subject, e))

    def mesh(self, subject: str, expression: str):
        """FaceMesh of one registration: the ``.npy`` vertices, with the baked texture and shared UVs.

        When ``<expr>.obj`` (written by ``write_obj=True``) is beside the ``.npy`` and has the
        topology's vertex and face counts, its UVs (the shared layout of
        :mod:`facereg.registration.texture`) and texture are kept and only the vertex positions
        are taken from the ``.npy`` (full float64 precision). Otherwise the mesh has no texture.
        """
        from facereg.io import load_mesh
        from facereg.mesh import FaceMesh

        vertices = self.vertices(subject, expression)
        name = f"{subject}/{expression} (registered)"
        obj = self.root / subject / f"{expression}.obj"
        if obj.is_file():
            textured = load_mesh(obj, unit="mm")
            if textured.vertex_count == len(vertices) and np.array_equal(textured.faces, self.faces):
                return dataclasses.replace(textured.with_vertices(vertices), name=name)
        return FaceMesh(vertices, self.faces, name=name)


def open_registered(root: Path | str) -> RegisteredDataset:
    """Open a registered dataset folder written by :func:`register_dataset`."""
    root = Path(root)
    try:
        manifest = json.loads((root / "manifest.json").read_text())
    except FileNotFoundError:
        raise DatasetError("not a registered dataset (no manifest.json); run "
                           "`facereg register-dataset` first", path=root) from None
    except (OSError, json.JSONDecodeError) as exc:
        raise DatasetError(f"cannot read manifest.json: {exc}", path=root) from None
    if manifest.get("format") != FORMAT_NAME:
        raise DatasetError(f"manifest.json is not a {FORMAT_NAME!r} manifest", path=root)
    if not (root / "topology.npz").is_file():
        raise DatasetError("topology.npz is missing", path=root)
    return RegisteredDataset(root, manifest)


__all__ = ["register_dataset", "open_registered", "RegisteredDataset", "save_registration",
           "sidecar_path", "list_scans", "EXPRESSIONS"]
