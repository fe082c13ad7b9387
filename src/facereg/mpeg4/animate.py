"""MPEG-4 animation of a face: expressions, visemes, .fap playback, and fitting FAPs to a scan.

Entry points the CLI calls (thin wrappers over :mod:`facereg.mpeg4.deform`):

* :func:`mpeg4_expression` - one of the six expressions (FAP 2 recipes), neutral -> expression -> neutral;
* :func:`mpeg4_visemes` - a phoneme string -> viseme FAP stream;
* :func:`mpeg4_play` - a .fap file;

  each returns an :class:`Mpeg4Animation`: one morph target per used FAP (or per rotation interval),
  normalised for export (:func:`animation`): named ``FAP_03_open_jaw``, each target the displacement
  at a documented amplitude (``amplitudes``: the FAP value at weight 1, in FAPU: the animation's
  peak of that FAP), so every weight is in [-1, 1] ([0, 1] for rotation intervals) - a GLB stores exactly this and an MP4 renders
  :meth:`Mpeg4Animation.frames`. (The GLB/MP4 writers live above this layer: export and
  render may not be imported from mpeg4.)
* :func:`mpeg4_fit` / :func:`fit_faps` - the FAP values that best reproduce an expression of the same
  face in the same topology (bounded linear least squares over the FAP basis) -> .fap.
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import lsq_linear

from facereg import geometry
from facereg.errors import FaceRegError, InputFileError
from facereg.io.fap import FapStream, fap_stream_from_amplitudes, read_fap, write_fap
from facereg.mpeg4.deform import (LINEAR_SCALE, SURFACE_FAPS, FapBasis, basis_for, build_basis, effective_faps,
                                  surface_graph, used_faps)
from facereg.mpeg4.face import Mpeg4Face, load_face
from facereg.mpeg4.recipes import expand_high_level, expression_faps, phonemes_to_fap_stream
from facereg.mpeg4.tables import FAPS

def expression(face: Mpeg4Face, name: int | str, intensity: float = 1.0, *,
               basis: FapBasis | None = None) -> NDArray[np.float64]:
    """(n, 3) vertices of `face` showing expression `name` ("joy", ..., or its id 1-6) at `intensity`."""
    values = expression_faps(name, intensity)
    return play_values(face, values[None], basis=basis)[0]


def stream_values(stream: FapStream) -> NDArray[np.float64]:
    """(frames, 68) effective low-level FAP values of a stream: FAP 1/2 expanded into their recipes,
    masked FAPs held at their last sent value (a .fap frame sends only what changes), the inner-lip
    policy of :func:`~facereg.mpeg4.deform.effective_faps` applied."""
    values = expand_high_level(stream, hold=True)
    sent = np.maximum.accumulate(stream.mask, axis=0)
    return effective_faps(values, sent)


def play_values(face: Mpeg4Face, values: ArrayLike, *, basis: FapBasis | None = None) -> NDArray[np.float64]:
    """(frames, n, 3) vertices for (frames, 68) FAP values (effective values: see :func:`stream_values`)."""
    values = effective_faps(values)
    basis = basis_for(face, values) if basis is None else basis
    return face.vertices[None] + basis.displacements(values)


def play(stream: FapStream, face: Mpeg4Face, *, basis: FapBasis | None = None) -> NDArray[np.float64]:
    """(frames, n, 3) vertices of `face` playing a FAP stream."""
    return play_values(face, stream_values(stream), basis=basis)


class Mpeg4Animation(NamedTuple):
    """An animation of a face as morph targets with animated weights (what a GLB stores).

    ``frames()`` gives the vertices per frame (what an MP4 shows); ``texture`` holds the keyword
    arguments (uv, face_uv, texture or vertex_colors) for :func:`facereg.export.gltf.write_glb` and
    :func:`facereg.render.raster.render_mesh`. Writing files belongs to the layers above
    (export/render may not be imported from mpeg4): ``write_glb(out, vertices=a.vertices,
    faces=a.faces, morph_targets=a.targets, animation=(a.times_s, a.weights), **a.texture)``, or
    ``write_video(out, render_sequence(a.frames(), a.faces, **a.texture), fps=a.frame_rate)``.
    """

    name: str
    vertices: NDArray[np.float64]         # (n, 3) neutral, mm
    faces: NDArray[np.int64]              # (m, 3)
    targets: dict                         # name -> (n, 3) displacement at weight 1, mm
    times_s: NDArray[np.float64]          # (f,) keyframe times
    weights: NDArray[np.float64]          # (f, k) morph weights
    frame_rate: float
    texture: dict
    unsupported: tuple                    # FAP numbers in the input a surface face cannot show
    amplitudes: dict = {}                 # name -> {"fap", "from", "to"}: FAP values (FAPU) at weight 0 and 1
    to_head: NDArray | None = None        # (4, 4) rigid face frame -> head (MPEG-4) frame, for exports

    @property
    def frame_count(self) -> int:
        return len(self.times_s)

    def frames(self) -> NDArray[np.float64]:
        """(f, n, 3) vertices per frame."""
        stacked = np.stack(list(self.targets.values())).reshape(len(self.targets), -1)
        return self.vertices[None] + (self.weights @ stacked).reshape(len(self.weights), -1, 3)


def _texture_args(face: Mpeg4Face) -> dict:
    mesh = face.mesh
    if mesh is not None and mesh.texture is not None and mesh.uv is not None:
        return {"uv": mesh.uv, "face_uv": mesh.face_uv, "texture": mesh.texture}
    if mesh is not None and mesh.vertex_colors is not None and not mesh.colors_are_false:
        return {"vertex_colors": mesh.vertex_colors}
    return {}


def target_name(fap: int, start: float, stop: float, *, linear: bool, single: bool) -> str:
    """Readable morph target name: ``FAP_03_open_jaw`` for a linear FAP or a rotation FAP with one
    interval on its side (``..._neg`` for the negative side), ``FAP_03_open_jaw_150_to_300`` for one
    interval of several (FAP values in FAPU)."""
    base = f"FAP_{fap:02d}_{FAPS[fap].name}"
    if linear or (single and start == 0.0):
        return base if linear or stop > 0 else f"{base}_neg"
    return f"{base}_{start:g}_to_{stop:g}"


def _amplitude(fap: int, values: NDArray) -> float:
    """FAP value (FAPU) a linear target shows at weight 1: the animation's peak of that FAP, so every
    weight is in [-1, 1], and in [0, 1] when the FAP moves one way only (the peak keeps its sign).
    (The FAP's typical extent, doc 5's slider limits, would put weight 1 at up to 58 mm on james.)"""
    column = values[:, fap - 1]
    peak = float(column[np.argmax(np.abs(column))])
    return peak if (column >= 0).all() or (column <= 0).all() else abs(peak)


def animation(face: Mpeg4Face, values: NDArray, *, frame_rate: float, name: str = "mpeg4",
              unsupported: tuple = ()) -> Mpeg4Animation:
    """The animation of (frames, 68) effective FAP values on `face`, normalised for export.

    One morph target per used linear FAP, the displacement at the FAP's peak value in the animation
    (:func:`_amplitude`; weight = value / peak, in [-1, 1]), and one per rotation interval that
    the animation reaches (weight = the interval's fraction, in [0, 1]); names from
    :func:`target_name`, amplitudes in ``Mpeg4Animation.amplitudes``.
    """
    if not np.isfinite(frame_rate) or frame_rate <= 0:
        raise FaceRegError(f"frame rate must be > 0, got {frame_rate}")
    basis = basis_for(face, values)
    weights = basis.weights(values)
    frames = len(values)
    keep = np.flatnonzero(np.abs(weights).max(axis=0) > 0) if weights.size else np.zeros(0, np.int64)
    amplitudes: dict = {}
    if len(keep) == 0:   # nothing moves: one zero target keeps the animation valid
        targets = {"neutral": np.zeros((face.vertex_count, 3))}
        weights = np.zeros((frames, 1))
    else:
        targets = {}
        columns = []
        for k in keep:
            fap, start, stop, linear = int(basis.fap[k]), float(basis.start[k]), float(basis.stop[k]), bool(basis.linear[k])
            if linear:
                amplitude = _amplitude(fap, values)
                scale = amplitude / LINEAR_SCALE
                start, stop = 0.0, amplitude
            else:
                scale = 1.0
            same_side = [j for j in range(len(basis.fap)) if basis.fap[j] == fap and not basis.linear[j]
                         and np.sign(basis.stop[j]) == np.sign(stop)]
            label = target_name(fap, start, stop, linear=linear, single=len(same_side) <= 1)
            targets[label] = basis.targets[k] * scale
            columns.append(weights[:, k] / scale)
            amplitudes[label] = {"fap": fap, "from": start, "to": stop}
        weights = np.stack(columns, axis=1)
    times = np.arange(frames) / frame_rate
    if frames == 1:   # a single pose: hold it for one frame so players have a clip
        times, weights = np.array([0.0, 1.0 / frame_rate]), np.repeat(weights, 2, axis=0)
    return Mpeg4Animation(name, face.vertices, face.faces, targets, times, weights, float(frame_rate),
                          _texture_args(face), tuple(unsupported), amplitudes, face.to_mpeg4)


def _unsupported(values: NDArray) -> tuple:
    used = set(used_faps(values))
    return tuple(sorted(n for n in used if n not in SURFACE_FAPS and n > 2 and n not in range(4, 14)))


def _face(face: Mpeg4Face | Path | str) -> Mpeg4Face:
    return face if isinstance(face, Mpeg4Face) else load_face(face)


def mpeg4_play(fap_path: Path | str, *, face: Mpeg4Face | Path | str) -> Mpeg4Animation:
    """A .fap file played on a face (an :class:`Mpeg4Face` or a registered mesh path)."""
    stream = read_fap(fap_path)
    face = _face(face)
    values = stream_values(stream)
    # the effective values differ from the expanded stream only in the lip FAPs (inner -> outer
    # partner), which are never unsupported: the same set as from expand_high_level(stream)
    return animation(face, values, frame_rate=stream.frame_rate, name=Path(fap_path).stem,
                     unsupported=_unsupported(values))


def expression_track(name: int | str, *, intensity: float = 1.0, frame_rate: float = 25.0,
                     duration_s: float = 2.0) -> NDArray[np.float64]:
    """(frames, 68) FAP values ramping neutral -> expression -> neutral (smooth-step in and out)."""
    frames = max(int(round(duration_s * frame_rate)), 2)
    phase = np.linspace(0.0, 1.0, frames)
    ramp = np.clip(np.minimum(phase, 1.0 - phase) * 3.0, 0.0, 1.0)
    ramp = ramp * ramp * (3 - 2 * ramp)
    return ramp[:, None] * expression_faps(name, intensity)[None]


def mpeg4_expression(face: Mpeg4Face | Path | str, name: int | str, *, intensity: float = 1.0,
                     duration_s: float = 2.0, frame_rate: float = 25.0) -> Mpeg4Animation:
    """An MPEG-4 expression (FAP 2 recipe) on a face: neutral -> expression -> neutral."""
    values = effective_faps(expression_track(name, intensity=intensity, frame_rate=frame_rate,
                                             duration_s=duration_s))
    return animation(_face(face), values, frame_rate=frame_rate, name=str(name))


def mpeg4_visemes(phonemes: str, *, face: Mpeg4Face | Path | str, frame_rate: float = 25.0,
                  phoneme_duration_s: float = 0.12) -> Mpeg4Animation:
    """A phoneme string (SAMPA or ARPAbet, optional durations "p:0.08") spoken by a face."""
    stream = phonemes_to_fap_stream(phonemes, frame_rate=frame_rate, phoneme_duration_s=phoneme_duration_s)
    return animation(_face(face), stream_values(stream), frame_rate=frame_rate, name="visemes")


# --- fitting ---------------------------------------------------------------------------------------------
#: FAPs the fit uses: every surface FAP but the head rotations (the expression is aligned rigidly first).
FIT_FAPS = tuple(n for n in SURFACE_FAPS if n not in (48, 49, 50))


class FapFit(NamedTuple):
    values: NDArray[np.float64]       # (68,) fitted FAP values (FAPU), 0 for FAPs not fitted
    aligned: NDArray[np.float64]      # (n, 3) the expression rigidly aligned to the neutral face
    fitted: NDArray[np.float64]       # (n, 3) the neutral face deformed by `values`
    rms_mm: float                     # RMS vertex error of the fit (over `vertex_mask`)
    baseline_rms_mm: float            # RMS of the expression against the undeformed neutral
    vertex_mask: NDArray[np.bool_]    # (n,) vertices that were fitted and measured


def _linear_jaw(basis: FapBasis) -> tuple[NDArray, NDArray, NDArray]:
    """Columns (3n, k) of the basis per unit FAP value, using each rotation FAP's first interval."""
    columns, faps, scale = [], [], []
    k, n, _ = basis.targets.shape
    for index in range(k):
        first = basis.linear[index] or basis.start[index] == 0.0
        if not first or (not basis.linear[index] and basis.fap[index] in faps):
            continue
        step = basis.stop[index] - basis.start[index]
        columns.append(basis.targets[index].reshape(-1) / step)
        faps.append(int(basis.fap[index]))
        scale.append(step)
    return np.stack(columns, axis=1), np.array(faps), np.array(scale)


def fit_basis(neutral_face: Mpeg4Face, *, faps=FIT_FAPS) -> FapBasis:
    """The FAP basis :func:`fit_faps` fits over (build once per neutral face, pass as ``basis=``)."""
    return build_basis(neutral_face, faps=faps, graph=surface_graph(neutral_face))


def fit_faps(expression_vertices: ArrayLike, neutral_face: Mpeg4Face, *, faps=FIT_FAPS,
             align: bool = True, vertex_mask: ArrayLike | None = None, name: str = "fit",
             basis: FapBasis | None = None) -> FapFit:
    """FAP values that best reproduce an expression of the same face (same vertex order).

    Parameters
    ----------
    expression_vertices : (n, 3) float
        The expression in the neutral face's topology (e.g. two registrations of one person), mm.
    neutral_face : Mpeg4Face
        The neutral face; its FAP basis is the model.
    faps : sequence of int
        FAPs to fit (default every surface FAP but head rotation).
    align : bool
        First align the expression rigidly to the neutral (iterated, down-weighting the moving
        vertices); off when both are already in one frame.
    vertex_mask : (n,) bool, optional
        Vertices to fit and measure (default: every vertex).
    basis : FapBasis, optional
        A precomputed :func:`fit_basis` of `neutral_face` and `faps` (several expressions of one face).

    Returns
    -------
    FapFit
        Bounded least squares (``scipy.optimize.lsq_linear``) of the displacement over the basis,
        each FAP within its typical range (doc 5: Greta's slider limits, open_jaw >= 0); the
        rotation FAP open_jaw is linearised by its first interval.
    """
    face = neutral_face
    target = np.asarray(expression_vertices, dtype=np.float64)
    if target.shape != face.vertices.shape:
        raise FaceRegError(f"the expression has {len(target)} vertices, the neutral face "
                           f"{face.vertex_count}: both must be registered to the same topology")
    mask = np.ones(face.vertex_count, dtype=bool) if vertex_mask is None else np.asarray(vertex_mask, bool)
    aligned = target
    if align:
        weights = mask.astype(np.float64)
        for _ in range(4):
            fit = geometry.similarity_align(target, face.vertices, weights=weights + 1e-9, allow_scale=False)
            aligned = geometry.transform_points(target, fit.matrix)
            residual = np.linalg.norm(aligned - face.vertices, axis=1)
            scale = np.median(residual[mask]) * 2.0 + 1e-6
            weights = mask / (1.0 + (residual / scale) ** 2)
    basis = fit_basis(face, faps=faps) if basis is None else basis
    matrix, fap_numbers, _ = _linear_jaw(basis)
    rows = np.repeat(mask, 3)
    delta = (aligned - face.vertices).reshape(-1)
    lower = np.array([0.0 if not FAPS[n].bidirectional else (FAPS[n].typical_range or (-1860, 1860))[0]
                      for n in fap_numbers])
    upper = np.array([(FAPS[n].typical_range or (-1860, 1860))[1] for n in fap_numbers])
    upper = np.maximum(upper, 1.0)
    result = lsq_linear(matrix[rows], delta[rows], bounds=(lower, upper), method="trf", lsmr_tol="auto")
    values = np.zeros(68)
    values[fap_numbers - 1] = result.x
    fitted = face.vertices + (matrix @ result.x).reshape(-1, 3)
    error = np.linalg.norm(fitted - aligned, axis=1)[mask]
    baseline = np.linalg.norm(face.vertices - aligned, axis=1)[mask]
    return FapFit(values, aligned, fitted, float(np.sqrt(np.mean(error ** 2))),
                  float(np.sqrt(np.mean(baseline ** 2))), mask)


def fit_stream(fit: FapFit, *, name: str = "fit", frame_rate: float = 25.0) -> FapStream:
    """A one-frame FAP stream of fitted values (FAPs fitted to 0 are left out of the mask)."""
    values = np.where(np.abs(fit.values) >= 0.5, np.round(fit.values), np.nan)
    values[:2] = np.nan
    return fap_stream_from_amplitudes(values[None], frame_rate=frame_rate, name=name)


def mpeg4_fit(expression_path: Path | str, *, neutral: Path | str, out: Path | str) -> FapFit:
    """Fit FAPs to a registered expression against its registered neutral and write a .fap file."""
    out = Path(out)
    if out.suffix.lower() != ".fap":
        raise FaceRegError(f"output must be a .fap file, got {out.name!r}")
    from facereg.io import load_mesh

    face = load_face(neutral)
    expression_mesh = load_mesh(expression_path, load_texture=False)
    if expression_mesh.vertex_count != face.vertex_count:
        raise InputFileError(f"{expression_mesh.vertex_count} vertices, but the neutral has "
                             f"{face.vertex_count}: register both with the same base and levels",
                             path=Path(expression_path))
    fit = fit_faps(expression_mesh.vertices, face)
    write_fap(out, fit_stream(fit, name=out.name))
    return fit
