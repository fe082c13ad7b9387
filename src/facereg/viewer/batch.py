"""Batch review: a folder of scans with their landmark files, corrected one after the other, worst first;
or the output folder of `facereg batch`, in its report's order (worst first)."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from facereg.errors import FaceRegError, InputFileError
from facereg.io.landmarks import read_landmarks

MESH_SUFFIXES = (".obj", ".ply", ".stl", ".glb")
#: Landmark file names tried beside a scan STEM.EXT, in this order.
LANDMARK_NAMES = ("{stem}.landmarks.json", "{stem}.json", "{stem}.pp", "{stem}.ljson")


class BatchItem(NamedTuple):
    mesh_path: Path
    landmarks_path: Path
    out_path: Path                 # STEM.corrected.json beside the landmarks
    mean_confidence: float         # NaN when the file carries no confidence
    unit: str | None = None        # the scan's unit when known (a batch record's)


def find_batch_items(folder: Path | str) -> list[BatchItem]:
    """Every scan under `folder` with a landmark file beside it, worst (lowest mean confidence) first.

    A scan ``STEM.obj|.ply|.stl|.glb`` pairs with the first of ``STEM.landmarks.json``, ``STEM.json``,
    ``STEM.pp``, ``STEM.ljson`` that exists; files without a confidence come last, by path.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise InputFileError("--batch needs a folder of scans with their landmark files", path=folder)
    batch_items = _batch_output_items(folder)
    if batch_items is not None:
        return batch_items
    items = []
    for mesh_path in sorted(p for p in folder.rglob("*") if p.suffix.lower() in MESH_SUFFIXES and p.is_file()):
        for pattern in LANDMARK_NAMES:
            landmarks_path = mesh_path.with_name(pattern.format(stem=mesh_path.stem))
            if landmarks_path.is_file():
                break
        else:
            continue
        confidence = float("nan")
        try:
            extras = read_landmarks(landmarks_path, unit="mm").extras   # the unit does not matter here
            if "confidence" in extras:
                confidence = float(np.mean(extras["confidence"]))
        except FaceRegError:
            pass      # reported when the scan is opened
        stem = landmarks_path.name.removesuffix(".landmarks.json").removesuffix(landmarks_path.suffix)
        items.append(BatchItem(mesh_path, landmarks_path, landmarks_path.with_name(f"{stem}.corrected.json"),
                               confidence))
    if not items:
        raise InputFileError("no scan with a landmark file beside it (STEM.obj + STEM.json, "
                             "STEM.landmarks.json, .pp or .ljson)", path=folder)
    return sorted(items, key=lambda item: (np.isnan(item.mean_confidence),
                                           np.nan_to_num(item.mean_confidence), str(item.mesh_path)))


def _batch_output_items(folder: Path) -> list[BatchItem] | None:
    """The scans of a `facereg batch` output folder in its report's order (failures, then the lowest
    coverage and the worst alignment first), with the landmarks each used (``<person>/<expr>.landmarks.json``,
    else the scan's own landmark file); Save and next writes ``<person>/<expr>.corrected.json`` there,
    which the next `facereg batch` run into this folder uses as the scan's landmarks. None when `folder`
    is not a batch output."""
    try:
        manifest = json.loads((folder / "manifest.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(manifest, dict) or manifest.get("command") != "batch":
        return None
    records = manifest.get("scans", []) + manifest.get("failures", [])
    try:
        order = json.loads((folder / "report.json").read_text(encoding="utf-8"))["records"]
        rank = {(r["person"], r["expression"]): i for i, r in enumerate(order)}
    except (OSError, ValueError, KeyError, TypeError):
        rank = {}
    items = []
    for record in sorted(records, key=lambda r: rank.get((r.get("person"), r.get("expression")), len(rank))):
        person, expression, mesh = record.get("person"), record.get("expression"), record.get("mesh")
        if not (person and expression and mesh) or not Path(mesh).is_file():
            continue
        used = folder / person / f"{expression}.landmarks.json"
        source = record.get("landmarks_source")
        if not used.is_file():
            used = Path(source) if source and source != "auto" else None
        if used is None or not used.is_file():
            continue
        confidence = (record.get("landmark_confidence") or {}).get("mean", float("nan"))
        items.append(BatchItem(Path(mesh), used, folder / person / f"{expression}.corrected.json",
                               float(confidence), record.get("unit")))
    if not items:
        raise InputFileError("a `facereg batch` output with no scan to review (no landmarks used and no "
                             "input scan found); run the batch first", path=folder)
    return items


class Batch:
    """The queue of a batch review: opens item i as a session with `open_item(item)`.

    The next item is loaded in the background while the current one is reviewed.
    """

    def __init__(self, items: list[BatchItem], open_item: Callable[[BatchItem], object]):
        self.items = items
        self.open_item = open_item
        self.index = 0
        self._preloaded: dict[int, object] = {}
        self._loaders: dict[int, threading.Thread] = {}
        self._lock = threading.Lock()

    def first(self):
        session = self.open_item(self.items[0])
        self._preload(1)
        return session

    def _preload(self, index: int) -> None:
        if index >= len(self.items):
            return

        def load():
            try:
                session = self.open_item(self.items[index])
            except FaceRegError as exc:
                session = exc          # raised when the user gets there
            with self._lock:
                self._preloaded[index] = session

        thread = threading.Thread(target=load, daemon=True)
        self._loaders[index] = thread
        thread.start()

    def advance(self):
        """The next item's session (None at the end); FaceRegError if it cannot be opened."""
        self.index += 1
        if self.index >= len(self.items):
            return None
        loader = self._loaders.pop(self.index, None)
        if loader is not None:
            loader.join()
        with self._lock:
            session = self._preloaded.pop(self.index, None)
        if session is None:
            session = self.open_item(self.items[self.index])
        if isinstance(session, FaceRegError):
            raise session
        self._preload(self.index + 1)
        return session

    def status(self) -> dict:
        item = self.items[min(self.index, len(self.items) - 1)]
        return {"index": self.index, "count": len(self.items), "name": item.mesh_path.name}
