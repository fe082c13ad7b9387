"""Synthetic scan database: a virtual scanner over ICT-FaceKit, with exact ground truth.

The paper measures its method on 210 raw scans (30 people x 7 expressions). This module makes the
closest thing with known answers: :func:`synthesize_dataset` draws people (100 identity weights
~ N(0, 1) and a procedural albedo, :mod:`facereg.datasets.albedo`), poses each person's seven
expressions (EMFACS recipes, :mod:`facereg.datasets.expressions`) in front of a virtual range
scanner (:mod:`facereg.datasets.scanner`) and writes the raw scans with their ground truth.

Layout of a dataset folder::

    DIR/manifest.json            generator and version, parameters, seed, subjects, expressions,
                                 expression recipes, camera, per-scan summary, files
    DIR/preview.png              contact sheet: subjects x expressions (photo | scan geometry)
    DIR/<subject>/<expr>.obj     raw scan, camera frame, mm (+ .mtl, + .png = the photo texture)
    DIR/<subject>/<expr>.landmarks.json   iBUG-68 ground truth (facereg JSON, mm, scan frame);
                                 extras "visible" (a camera ray reaches it and the noise-free scan
                                 surface passes within 0.5 mm), "line_of_sight", "scan_gap_mm"
                                 (that distance; -1 off the scan); 48 points: ``.to_scheme("facereg48")``
    DIR/<subject>/<expr>.gt.npz  vertex_face (n,) ICT triangle per scan vertex, vertex_barycentric
                                 (n, 3), ict_vertices (26719, 3) instance in the scan frame (mm),
                                 pose (4, 4) model (mm) -> scan frame, plus vertex_part (n,) uint8,
                                 vertex_noise_mm (n,), identity_weights (100,), expression_weights
                                 (57,) in IctModel.expression_names order, camera (3, 3) intrinsics

Frame: the camera is at the origin looking down -z, +y up, +x to the image's right (mm). A scan
vertex i is ``ict_vertices[faces[vertex_face[i]]]`` weighted by ``vertex_barycentric[i]`` plus
``vertex_noise_mm[i]`` along the camera ray. Subjects are ``s00, s01, ...``; expressions
neutral, joy, sadness, surprise, anger, disgust, fear.

Framings (``framings``, :data:`facereg.datasets.scanner.FRAMINGS`): face only (the default and the
paper-like database), whole head with hair cap, scalp, ears and neck, head and shoulders (a
clothed torso proxy, silhouette spikes), profile (45-70 degrees yaw); scan k of subject s gets
``framings[(s + k) % len(framings)]``, with a field of view widened per framing (same pixels).
``untextured_share`` of the scans are written geometry-only (just the ``.obj``: no UVs, no
photo). A widened database (:data:`WIDE`: all four framings, wide poses, a quarter
untextured) records ``framing``, ``textured`` and ``focal_px`` per scan in the manifest.

Determinism: every scan draws from its own generator seeded by (seed, subject, expression), so the
same seed gives the same bytes whatever the number of workers.
"""

from __future__ import annotations

import functools
import io
import json
import zipfile
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

import facereg
from facereg.datasets.albedo import cloth_colour, face_landmark_uv, hair_colour, paint_albedo
from facereg.datasets.expressions import EXPRESSIONS, RECIPES, expression_shape_weights, recipe_table
from facereg.datasets.scanner import (FRAMINGS, PART_CODES, Camera, hair_cap, part_codes, scan_instance,
                                      torso_proxy, transform_proxy)
from facereg.errors import DatasetError
from facereg.io import load_mesh, save_mesh
from facereg._pool import worker_pool
from facereg.io.atomic import atomic_output, atomic_write_text
from facereg.io.outputs import claim_output, staged_output
from facereg.io.image import write_png
from facereg.io.landmarks import Landmarks, read_landmarks, write_landmarks
from facereg.mesh import FaceMesh

GENERATOR = "facereg.datasets.synth"
GENERATOR_VERSION = 2
MANIFEST = "manifest.json"
PREVIEW = "preview.png"


@dataclass(frozen=True)
class SynthParams:
    """Everything that determines a dataset (written to the manifest)."""
    subjects: int = 30
    seed: int = 0
    expressions: tuple[str, ...] = EXPRESSIONS
    width: int = 300                 # range image, pixels
    height: int = 360
    field_mm: float = 260.0          # image height covers this much at the nominal distance
    distance_mm: float = 600.0       # nominal camera-to-head distance
    noise_mm: float = 0.1            # depth noise (standard deviation along the ray)
    holes: float = 2.0               # mean number of random holes per scan
    texture_scale: int = 2           # photo resolution / range resolution
    albedo_size: int = 1024          # face texture tile, pixels
    identity_scale: float = 1.0      # identity weights ~ N(0, scale^2), clipped to +-3 scale
    expression_variation: float = 1.0
    yaw_deg: float = 20.0            # pose ranges: uniform in +-value
    pitch_deg: float = 10.0
    roll_deg: float = 6.0
    shift_mm: float = 10.0           # head position: uniform in +-value (x, y), +-3x along z
    framings: tuple[str, ...] = ("face",)   # scan k of subject s has framings[(s + k) % len]
    untextured_share: float = 0.0    # share of scans written geometry-only (no UVs, no photo)
    profile_yaw_deg: tuple[float, float] = (45.0, 70.0)   # |yaw| of the profile framing

    @property
    def focal_px(self) -> float:
        return self.height * self.distance_mm / self.field_mm

    @property
    def camera(self) -> Camera:
        return Camera(self.width, self.height, self.focal_px)

    def framing_camera(self, framing: str) -> Camera:
        """The camera of one framing: same pixels, a field `FRAMINGS[framing].field_scale` wider."""
        return Camera(self.width, self.height, self.focal_px / FRAMINGS[framing].field_scale)


#: Pose ranges (degrees, uniform in +-value) of ``facereg data synth --pose``: ``narrow`` is the
#: paper-like database (pairs differ by up to 40 / 20 / 12 degrees), ``wide`` lets model/input
#: pairs differ by up to 70 yaw, 35 pitch and 35 roll (plus the profile framing's 45-70 yaw).
POSE_RANGES = {"narrow": {"yaw_deg": 20.0, "pitch_deg": 10.0, "roll_deg": 6.0},
               "wide": {"yaw_deg": 35.0, "pitch_deg": 17.5, "roll_deg": 17.5}}
#: What the widened landmark benchmark uses (``facereg data synth`` defaults).
WIDE = {"framings": ("face", "head", "shoulders", "profile"), "untextured_share": 0.25,
        **POSE_RANGES["wide"]}


def subject_name(index: int) -> str:
    return f"s{index:02d}"


def _rotation(yaw: float, pitch: float, roll: float) -> NDArray[np.float64]:
    """R = Rz(roll) Ry(yaw) Rx(pitch), angles in degrees (yaw about +y, pitch about +x)."""
    y, p, r = np.radians([yaw, pitch, roll])
    ry = np.array([[np.cos(y), 0, np.sin(y)], [0, 1, 0], [-np.sin(y), 0, np.cos(y)]])
    rx = np.array([[1, 0, 0], [0, np.cos(p), -np.sin(p)], [0, np.sin(p), np.cos(p)]])
    rz = np.array([[np.cos(r), -np.sin(r), 0], [np.sin(r), np.cos(r), 0], [0, 0, 1]])
    return rz @ ry @ rx


def random_pose(params: SynthParams, pivot: NDArray, rng: np.random.Generator, *, yaw_deg: float | None = None,
                centre_mm: float = 0.0) -> tuple[NDArray, dict]:
    """(4, 4) model (mm) -> camera frame: rotate about `pivot`, then place in front of the camera.

    `yaw_deg` replaces the drawn yaw (profile framing; the draws stay the same); the pivot sits
    `centre_mm` above the optical axis (room for the shoulders below).
    """
    angles = {"yaw_deg": rng.uniform(-1, 1) * params.yaw_deg, "pitch_deg": rng.uniform(-1, 1) * params.pitch_deg,
              "roll_deg": rng.uniform(-1, 1) * params.roll_deg}
    if yaw_deg is not None:
        angles["yaw_deg"] = yaw_deg
    shift = rng.uniform(-1, 1, size=3) * params.shift_mm * np.array([1.0, 1.0, 3.0])
    rotation = _rotation(angles["yaw_deg"], angles["pitch_deg"], angles["roll_deg"])
    translation = np.array([0.0, centre_mm, -params.distance_mm]) + shift
    pose = np.eye(4)
    pose[:3, :3] = rotation
    pose[:3, 3] = translation - rotation @ pivot
    return pose, {**{k: round(float(v), 4) for k, v in angles.items()},
                  "translation_mm": [round(float(v), 4) for v in translation]}


def identity_weights(params: SynthParams, subject: int, count: int) -> NDArray[np.float64]:
    """(count,) identity weights of one subject (seeded by (seed, subject))."""
    rng = np.random.default_rng([params.seed, subject, 0])
    weights = rng.normal(0.0, params.identity_scale, size=count)
    return np.clip(weights, -3 * params.identity_scale, 3 * params.identity_scale)


# ----- worker side ---------------------------------------------------------------------------------
_MODEL = None


def _model():
    global _MODEL
    if _MODEL is None:
        from facereg.models.ict import load_ict

        _MODEL = load_ict()
    return _MODEL


@functools.lru_cache(maxsize=1)
def _model_tables():
    model = _model()
    pivot = model.neutral[model.landmark_vertices()].mean(axis=0)
    return part_codes(model), face_landmark_uv(model), pivot


@functools.lru_cache(maxsize=2)
def _albedo(seed: int, subject: int, size: int):
    model = _model()
    _, landmark_uv, _ = _model_tables()
    return paint_albedo(model, rng=np.random.default_rng([seed, subject, 1000]), size=size,
                        landmark_uv=landmark_uv)


def _write_npz(path: Path, arrays: dict) -> None:
    """np.savez_compressed with fixed zip timestamps, so equal arrays give equal bytes."""
    with atomic_output(path) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as archive:
            for name in sorted(arrays):
                buffer = io.BytesIO()
                np.lib.format.write_array(buffer, np.ascontiguousarray(arrays[name]), allow_pickle=False)
                info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
                info.compress_type = zipfile.ZIP_DEFLATED
                archive.writestr(info, buffer.getvalue())


def _geometry_view(scan, camera: Camera) -> NDArray[np.uint8]:
    """(h, w, 3) grey shading of the scan geometry in its own range image (black = no vertex)."""
    mesh = scan.mesh
    image = np.zeros((camera.height, camera.width), np.float64)
    rows = np.round((1.0 - mesh.uv[:, 1]) * camera.height - 0.5).astype(int)
    cols = np.round(mesh.uv[:, 0] * camera.width - 0.5).astype(int)
    view = -mesh.vertices / np.linalg.norm(mesh.vertices, axis=1, keepdims=True)
    light = np.einsum("ij,ij->i", mesh.vertex_normals, view)
    image[rows, cols] = 0.15 + 0.85 * np.clip(light, 0, 1)
    return np.repeat(np.round(image * 255).astype(np.uint8)[:, :, None], 3, axis=2)


def _thumbnail(scan, camera: Camera, cell: tuple[int, int]) -> NDArray[np.uint8]:
    """Photo and geometry side by side, cropped to the scan and resized to `cell` (w, h) each."""
    mesh = scan.mesh
    rows = (1.0 - mesh.uv[:, 1]) * camera.height
    cols = mesh.uv[:, 0] * camera.width
    if not len(rows):
        return np.zeros((cell[1], 2 * cell[0], 3), np.uint8)
    r0, r1 = np.percentile(rows, [0.5, 99.5])
    c0, c1 = np.percentile(cols, [0.5, 99.5])
    aspect = cell[0] / cell[1]
    half_h = max((r1 - r0) / 2, (c1 - c0) / 2 / aspect) * 1.04
    half_w = half_h * aspect
    cr, cc = (r0 + r1) / 2, (c0 + c1) / 2
    out = []
    for image, scale in ((mesh.texture, mesh.texture.shape[0] / camera.height), (_geometry_view(scan, camera), 1.0)):
        box = np.round(np.array([cc - half_w, cr - half_h, cc + half_w, cr + half_h]) * scale).astype(int)
        pad = max(0, -box.min(), box[2] - image.shape[1], box[3] - image.shape[0])
        padded = np.pad(image, ((pad, pad), (pad, pad), (0, 0)))
        crop = padded[box[1] + pad:box[3] + pad, box[0] + pad:box[2] + pad]
        out.append(cv2.resize(crop, cell, interpolation=cv2.INTER_AREA))
    return np.hstack(out)


def scan_framing(params: SynthParams, subject: int, expression_index: int) -> str:
    """The framing of one scan: ``framings[(subject + expression_index) % len(framings)]``, so
    every framing meets every other in protocol II and III pairs."""
    return params.framings[(subject + expression_index) % len(params.framings)]


def _synthesize_scan(out_dir: str, params: SynthParams, subject: int, expression_index: int,
                     cell: tuple[int, int]) -> dict:
    """Make, write and summarise one scan (runs in a worker)."""
    import time

    start = time.perf_counter()
    model = _model()
    codes, _, pivot = _model_tables()
    expression = params.expressions[expression_index]
    name = subject_name(subject)
    rng = np.random.default_rng([params.seed, subject, 1 + EXPRESSIONS.index(expression)])
    # the framing's own draws come from a second generator, so face-framed scans keep their bytes
    extra = np.random.default_rng([params.seed, subject, 1 + EXPRESSIONS.index(expression), 101])
    framing = scan_framing(params, subject, expression_index)
    setup = FRAMINGS[framing]
    textured = not (params.untextured_share > 0 and extra.random() < params.untextured_share)
    shape_weights = expression_shape_weights(expression, rng=rng, variation=params.expression_variation)
    id_weights = identity_weights(params, subject, model.identity_count)
    ex_weights = model.expression_weight_vector(shape_weights)
    instance = model.instance(id_weights, ex_weights)
    profile_yaw = None
    if setup.profile:
        profile_yaw = float(extra.choice([-1.0, 1.0]) * extra.uniform(*params.profile_yaw_deg))
    pose, pose_info = random_pose(params, pivot, rng, yaw_deg=profile_yaw, centre_mm=setup.centre_mm)
    posed = instance @ pose[:3, :3].T + pose[:3, 3]
    proxies = []
    if setup.hair:
        person = np.random.default_rng([params.seed, subject, 2000])   # one hair colour per person
        proxies.append(hair_cap(model, instance, codes, extra, colour=hair_colour(person)))
    if setup.torso:
        person = np.random.default_rng([params.seed, subject, 2001])
        proxies.append(torso_proxy(model, instance, extra, colour=cloth_colour(person)))
    camera = params.framing_camera(framing)
    scan = scan_instance(model, posed, _albedo(params.seed, subject, params.albedo_size), camera,
                         rng=rng, noise_mm=params.noise_mm, holes=params.holes,
                         texture_scale=params.texture_scale, codes=codes, framing=framing,
                         proxies=tuple(transform_proxy(p, pose) for p in proxies))

    folder = Path(out_dir) / name
    folder.mkdir(parents=True, exist_ok=True)
    stem = folder / expression
    written = scan.mesh if textured else FaceMesh(vertices=scan.mesh.vertices, faces=scan.mesh.faces,
                                                   name=scan.mesh.name)
    save_mesh(stem.with_suffix(".obj"), written)
    landmarks = Landmarks.from_scheme("ibug68", scan.landmark_positions, vertex_index=scan.landmark_vertex,
                                      extras={"visible": scan.landmark_visible,
                                              "line_of_sight": scan.landmark_line_of_sight,
                                              "scan_gap_mm": np.round(np.where(np.isfinite(scan.landmark_gap_mm),
                                                                               scan.landmark_gap_mm, -1.0), 4)})
    write_landmarks(folder / f"{expression}.landmarks.json", landmarks)
    _write_npz(folder / f"{expression}.gt.npz", {
        "vertex_face": scan.vertex_face, "vertex_barycentric": scan.vertex_barycentric,
        "ict_vertices": posed, "pose": pose, "vertex_part": scan.vertex_part,
        "vertex_noise_mm": scan.vertex_noise_mm, "identity_weights": id_weights,
        "expression_weights": ex_weights, "camera": camera.matrix(),
        "landmark_model_vertices": model.landmark_vertices()})
    suffixes = (".obj", ".mtl", ".png") if textured else (".obj",)
    files = [f"{name}/{expression}{suffix}" for suffix in (*suffixes, ".landmarks.json", ".gt.npz")]
    summary = {"subject": name, "expression": expression, "vertices": scan.mesh.vertex_count,
               "faces": scan.mesh.face_count, "visible_landmarks": int(scan.landmark_visible.sum()),
               "pose": pose_info, "shape_weights": {k: round(v, 4) for k, v in sorted(shape_weights.items())},
               "files": files}
    if params.framings != ("face",) or params.untextured_share > 0:
        # (not in the old database's manifest, which keeps its bytes)
        summary.update({"framing": framing, "textured": textured, "focal_px": camera.focal_px})
    return {"summary": summary, "thumbnail": _thumbnail(scan, camera, cell),
            "seconds": time.perf_counter() - start}


def _init_worker() -> None:
    cv2.setNumThreads(1)
    _model()


# ----- public API ----------------------------------------------------------------------------------
def synthesize_dataset(out_dir: Path | str, *, subjects: int = 30, seed: int = 0, width: int = 300,
                       height: int = 360, noise_mm: float = 0.1, holes: float = 2.0,
                       expressions: Sequence[str] = EXPRESSIONS, texture_scale: int = 2,
                       workers: int = 2, progress: bool = True, preview: bool = True,
                       overwrite: bool = False, **options) -> Path:
    """Generate a synthetic scan database in `out_dir`; returns the manifest's path.

    Parameters
    ----------
    out_dir : path
        New or empty folder, or an earlier synthetic dataset (its files are overwritten).
    subjects : int
        Number of people (s00, s01, ...).
    seed : int
        Same seed, same bytes.
    width, height : int
        Range image in pixels; the default 300 x 360 gives about 55k-60k vertices per scan.
    noise_mm : float
        Depth noise along each ray (standard deviation, mm); 0 for exact surface points.
    holes : float
        Mean number of random holes (2-6 mm radius) per scan; 0 for none.
    expressions : sequence of str
        A subset of neutral, joy, sadness, surprise, anger, disgust, fear.
    texture_scale : int
        Photo resolution as a multiple of the range image.
    workers : int
        Processes; 1 runs in this process.
    progress : bool
        Show a progress bar (stderr).
    preview : bool
        Write ``preview.png`` (subjects x expressions contact sheet).
    overwrite : bool
        As in :func:`facereg.io.outputs.claim_output`; an earlier synthetic dataset in `out_dir` is
        replaced without it. The folder is written beside `out_dir` and swapped in when complete, so
        an interrupted run leaves the previous dataset (or none) and a re-run starts afresh.
    **options
        Other :class:`SynthParams` fields (field_mm, distance_mm, yaw_deg, ..., framings: some of
        :data:`facereg.datasets.scanner.FRAMINGS`, untextured_share); :data:`WIDE` holds the
        widened benchmark database's (``synthesize_dataset(out, **WIDE)``).

    Raises
    ------
    DatasetError
        Bad parameters, or `out_dir` holds files that are not a synthetic dataset.
    """
    out = Path(out_dir)
    unknown = set(options) - set(SynthParams.__dataclass_fields__)
    if unknown:
        raise TypeError(f"unknown options {sorted(unknown)}")
    bad = [e for e in expressions if e not in RECIPES]
    if bad:
        raise DatasetError(f"unknown expressions {bad}; use some of {', '.join(EXPRESSIONS)}")
    if subjects < 1 or subjects > 1000:
        raise DatasetError(f"subjects must be between 1 and 1000, got {subjects}")
    if width < 16 or height < 16 or width * height > 4_000_000:
        raise DatasetError(f"width and height must be at least 16 and width x height at most 4M pixels, "
                           f"got {width} x {height}")
    if not (np.isfinite(noise_mm) and np.isfinite(holes)) or noise_mm < 0 or holes < 0 or texture_scale < 1 or workers < 1:
        raise DatasetError("noise, holes must be finite and >= 0 and texture scale, workers >= 1")
    framings = tuple(options.get("framings", ("face",)))
    bad = [f for f in framings if f not in FRAMINGS]
    if bad or not framings:
        raise DatasetError(f"unknown framings {bad}; use some of {', '.join(FRAMINGS)}")
    if not 0.0 <= float(options.get("untextured_share", 0.0)) <= 1.0:
        raise DatasetError(f"untextured share must be between 0 and 1, got {options['untextured_share']}")
    if "framings" in options:
        options["framings"] = framings
    target = claim_output(out, command="data synth", folder=True, overwrite=overwrite)
    params = SynthParams(subjects=subjects, seed=seed, expressions=tuple(expressions), width=width,
                         height=height, noise_mm=float(noise_mm), holes=float(holes),
                         texture_scale=int(texture_scale), **options)
    _model()   # fail early (InputFileError) when the ICT model is missing
    with staged_output(target) as stage:
        manifest_name = _synthesize_into(stage, params, subjects=subjects, seed=seed, workers=workers,
                                         progress=progress, preview=preview)
    return out / manifest_name


def _synthesize_into(out: Path, params: SynthParams, *, subjects: int, seed: int, workers: int, progress: bool,
                     preview: bool) -> str:
    """Write every scan, the preview and the manifest into the (staged) folder `out`."""
    cell = (120, 150)
    tasks = [(s, e) for s in range(subjects) for e in range(len(params.expressions))]
    results: dict[tuple[int, int], dict] = {}

    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    bar = Progress(TextColumn("synthesizing scans"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                   console=Console(stderr=True), disable=not progress, transient=True)
    with bar:
        job = bar.add_task("scans", total=len(tasks))
        if workers == 1:
            for s, e in tasks:
                results[s, e] = _synthesize_scan(str(out), params, s, e, cell)
                bar.advance(job)
        else:
            context = get_context("forkserver")
            with worker_pool(workers, mp_context=context, initializer=_init_worker) as pool:
                futures = {pool.submit(_synthesize_scan, str(out), params, s, e, cell): (s, e) for s, e in tasks}
                from concurrent.futures import as_completed

                for future in as_completed(futures):
                    results[futures[future]] = future.result()
                    bar.advance(job)

    files = []
    if preview:
        from facereg.render import contact_sheet

        grid = [[results[s, e]["thumbnail"] for e in range(len(params.expressions))] for s in range(subjects)]
        sheet = contact_sheet(grid, row_labels=[subject_name(s) for s in range(subjects)],
                              col_labels=list(params.expressions), padding=4, font_size=14)
        write_png(out / PREVIEW, sheet)
        files.append(PREVIEW)
    scans = [results[task]["summary"] for task in tasks]
    camera = params.camera
    manifest = {
        "format": "facereg.synthetic-scans", "generator": GENERATOR, "generator_version": GENERATOR_VERSION,
        "facereg_version": facereg.__version__, "model": "ICT-FaceKit Face Model Light (MIT)",
        "seed": seed, "parameters": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(params).items()},
        "subjects": [subject_name(s) for s in range(subjects)], "expressions": list(params.expressions),
        "frame": "camera at the origin looking down -z, +y up, +x image right; millimetres",
        "camera": {"width": camera.width, "height": camera.height, "focal_px": camera.focal_px,
                   "texture_width": camera.width * params.texture_scale,
                   "texture_height": camera.height * params.texture_scale,
                   "intrinsics": camera.matrix().tolist()},
        **({"framings": {f: {"focal_px": params.framing_camera(f).focal_px,
                             "field_mm": params.field_mm * FRAMINGS[f].field_scale, **FRAMINGS[f]._asdict()}
                         for f in params.framings}} if params.framings != ("face",) else {}),
        "part_codes": PART_CODES, "landmarks": {"scheme": "ibug68", "file": "<subject>/<expr>.landmarks.json",
                                                "extras": ["visible", "line_of_sight", "scan_gap_mm"]},
        "expression_recipes": recipe_table(), "scans": scans,
        "files": files + [f for scan in scans for f in scan["files"]],
    }
    atomic_write_text(out / MANIFEST, json.dumps(manifest, indent=1) + "\n")
    return MANIFEST


@dataclass(frozen=True)
class SynthDataset:
    """A synthetic scan database on disk (see the module docstring for the layout)."""
    root: Path
    manifest: dict

    @property
    def subjects(self) -> tuple[str, ...]:
        return tuple(self.manifest["subjects"])

    @property
    def expressions(self) -> tuple[str, ...]:
        return tuple(self.manifest["expressions"])

    def _stem(self, subject: str, expression: str) -> Path:
        if subject not in self.subjects or expression not in self.expressions:
            raise DatasetError(f"no scan {subject}/{expression}; subjects {self.subjects[0]}..{self.subjects[-1]}, "
                               f"expressions {', '.join(self.expressions)}", path=self.root)
        return self.root / subject / expression

    def scans(self) -> list[tuple[str, str]]:
        """All (subject, expression) pairs, subject-major."""
        return [(s, e) for s in self.subjects for e in self.expressions]

    def scan_path(self, subject: str, expression: str) -> Path:
        return self._stem(subject, expression).with_suffix(".obj")

    def mesh(self, subject: str, expression: str) -> FaceMesh:
        return load_mesh(self.scan_path(subject, expression), unit="mm")

    def landmarks(self, subject: str, expression: str) -> Landmarks:
        path = self._stem(subject, expression).parent / f"{expression}.landmarks.json"
        return read_landmarks(path, unit="mm")

    def ground_truth(self, subject: str, expression: str) -> dict[str, NDArray]:
        path = self._stem(subject, expression).parent / f"{expression}.gt.npz"
        if not path.is_file():
            raise DatasetError("ground truth file missing; regenerate the dataset", path=path)
        with np.load(path, allow_pickle=False) as data:
            return {key: data[key] for key in data.files}


def open_dataset(root: Path | str) -> SynthDataset:
    """Open a folder written by :func:`synthesize_dataset` (DatasetError if it is not one)."""
    root = Path(root)
    path = root / MANIFEST
    if not path.is_file():
        raise DatasetError("no manifest.json: not a synthetic dataset (make one with facereg data synth)",
                           path=root)
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise DatasetError(f"manifest.json is not valid JSON ({exc})", path=path) from None
    if manifest.get("generator") != GENERATOR:
        raise DatasetError(f"manifest.json was not written by {GENERATOR}", path=path)
    return SynthDataset(root, manifest)


def ict_surface_points(ground_truth: dict, faces: NDArray) -> NDArray[np.float64]:
    """(n, 3) noise-free surface point of every scan vertex from the ground truth (scan frame, mm).

    `faces` is ``IctModel.faces``. Vertices on a proxy (hair cap, torso: ``vertex_face`` -1) are nan.
    """
    vertex_face = ground_truth["vertex_face"]
    corners = ground_truth["ict_vertices"][faces[np.maximum(vertex_face, 0)]]
    points = np.einsum("kj,kjd->kd", ground_truth["vertex_barycentric"], corners)
    points[vertex_face < 0] = np.nan
    return points


__all__ = ["SynthParams", "WIDE", "POSE_RANGES", "scan_framing", "SynthDataset", "synthesize_dataset",
           "open_dataset", "ict_surface_points",
           "random_pose", "identity_weights", "EXPRESSIONS"]
