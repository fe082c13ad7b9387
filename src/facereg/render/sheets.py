"""Contact sheets and videos of the animation results (paper figures 8-10): interpolation, transfer, caricature.

Each function renders with the CPU renderer (:func:`facereg.render.render_mesh`), one camera per
row so that the faces of a row are directly comparable, and returns an RGB image (save it with
:func:`facereg.render.save_png`). A small yaw (default 20 degrees) shows the side of the face,
where unreliable registrations show up first.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg.animation import MorphAnimation, exaggerate, frames_from_weights, sample_morph_animation
from facereg.registration.interior import frames_with_interior
from facereg.render.raster import contact_sheet, render_mesh, render_sequence, write_video


def _options(size: int, uv=None, face_uv=None, texture=None) -> dict:
    """Render options at `size` (antialias 2), textured when both `uv` and `texture` are given."""
    options = dict(size=size, antialias=2)
    if uv is not None and texture is not None:
        options.update(uv=uv, face_uv=face_uv, texture=texture)
    return options


def _animation_options(animation: MorphAnimation, size: int) -> dict:
    return _options(size, animation.uv, animation.face_uv, animation.texture)




def interpolation_sheet(animation: MorphAnimation, *, steps: int = 5, size: int = 256, yaw_deg: float = 20.0,
                        targets: Sequence[str] | None = None) -> NDArray[np.uint8]:
    """One row per morph target: the neutral blended into it at weights 0, 1/(steps-1), ..., 1 (fig. 9).

    Parameters
    ----------
    animation : MorphAnimation
        E.g. :func:`facereg.animation.animate_person`.
    steps : int
        Columns per row (>= 2).
    targets : sequence of str, optional
        Rows; default every target.
    """
    if steps < 2:
        raise ValueError("steps must be >= 2")
    names = list(animation.target_names if targets is None else targets)
    weights = np.linspace(0.0, 1.0, steps)
    rows = []
    for name in names:
        displacement = animation.displacements[animation.target_names.index(name)]
        frames = animation.vertices[None] + weights[:, None, None] * displacement[None]
        frames, faces, options = frames_with_interior(frames, animation.faces, _animation_options(animation, size))
        rows.append(render_sequence(frames, faces, yaw_deg=yaw_deg, **options))
    return contact_sheet(rows, row_labels=names, col_labels=[f"w = {w:.2f}" for w in weights])


def transfer_sheet(source: MorphAnimation, transferred: Sequence[MorphAnimation], *,
                   labels: Sequence[str] | None = None, size: int = 192, yaw_deg: float = 20.0,
                   expressions: Sequence[str] | None = None) -> NDArray[np.uint8]:
    """Source expressions (top row) and the same expressions transferred onto other faces (fig. 8).

    Parameters
    ----------
    source : MorphAnimation
        The source person's expressions (:func:`facereg.animation.animate_person`).
    transferred : sequence of MorphAnimation
        One per row (:func:`facereg.animation.transfer_person` / ``transfer_expressions``, e.g. one
        per method or per target person); each must have the expressions' targets.
    labels : sequence of str, optional
        Row labels of the transferred rows (default "transfer 1", ...).
    expressions : sequence of str, optional
        Columns after the neutral; default the source's targets.
    """
    names = list(source.target_names if expressions is None else expressions)
    labels = list(labels) if labels is not None else [f"transfer {i + 1}" for i in range(len(transferred))]
    rows = []
    for animation in [source, *transferred]:
        frames = np.stack([animation.vertices] + [animation.target(name) for name in names])
        frames, faces, options = frames_with_interior(frames, animation.faces, _animation_options(animation, size))
        rows.append(render_sequence(frames, faces, yaw_deg=yaw_deg, **options))
    return contact_sheet(rows, row_labels=[f"{source.name} (source)", *labels], col_labels=["neutral", *names])


def caricature_sheet(person: ArrayLike, mean: ArrayLike, faces: ArrayLike, *,
                     factors: Sequence[float] = (0.0, 1.0, 1.5, 2.0), uv: ArrayLike | None = None,
                     face_uv: ArrayLike | None = None, texture: ArrayLike | None = None, size: int = 256,
                     yaw_deg: float = 25.0, views: Sequence[float] | None = None,
                     reliable: ArrayLike | None = None) -> NDArray[np.uint8]:
    """``mean + f (person - mean)`` for each factor (0 the mean, 1 the person; fig. 10).

    Parameters
    ----------
    person, mean : (n, 3) float
        The person and the mean face aligned onto it (:func:`facereg.animation.mean_onto`;
        ``Caricature.mean``), mm.
    faces : (m, 3) int
    factors : sequence of float
        One column each.
    uv, face_uv, texture
        The person's texture (e.g. the registered mesh's shared UVs and baked texture).
    reliable : (n,) bool, optional
        Vertices on the scan in both faces; the difference elsewhere is filled smoothly
        (:func:`facereg.animation.exaggerate`).
    views : sequence of float, optional
        Yaw angles, one row each (default: just `yaw_deg`).
    """
    person = np.asarray(person, dtype=np.float64)
    mean = np.asarray(mean, dtype=np.float64)
    frames = np.stack([exaggerate(person, mean, f, faces=faces, reliable=reliable) for f in factors])
    options = _options(size, uv, face_uv, texture)
    views = [yaw_deg] if views is None else list(views)
    rows = [render_sequence(frames, faces, yaw_deg=yaw, **options) for yaw in views]
    labels = ["mean" if f == 0 else "person" if f == 1 else f"x{f:g}" for f in factors]
    return contact_sheet(rows, row_labels=[f"yaw {v:g}" for v in views] if len(views) > 1 else None,
                         col_labels=labels)


#: The six MPEG-4 expressions (FAP 2), in the standard's order, after the neutral.
MPEG4_EXPRESSIONS = ("neutral", "joy", "sadness", "anger", "fear", "disgust", "surprise")


def mpeg4_expression_sheet(faces, *, expressions: Sequence[str] = MPEG4_EXPRESSIONS, size: int = 256,
                           intensity: float = 1.0, yaw_deg: float = 0.0, shaded: bool = False) -> NDArray[np.uint8]:
    """One row per face, one column per MPEG-4 expression (paper fig. 13), each row framed on its face.

    Parameters
    ----------
    faces : mapping of str -> :class:`facereg.mpeg4.face.Mpeg4Face`
        Row label -> face (e.g. registered james and registered synthetic people).
    expressions : sequence of str
        Columns ("neutral" or an expression name; calibrated recipes,
        :data:`facereg.mpeg4.recipes.EXPRESSION_GAINS`).
    shaded : bool
        Render without the texture (shape only: creases and folds show best).
    """
    from facereg.mpeg4.animate import expression
    from facereg.render.raster import fit_camera

    rows = []
    for face in faces.values():
        landmarks = face.landmarks
        camera = fit_camera(landmarks + 0.3 * (landmarks - landmarks.mean(axis=0)), yaw_deg=yaw_deg)
        mesh = face.mesh
        options = dict(size=size, antialias=2, camera=camera)
        if not shaded and mesh is not None and mesh.texture is not None and mesh.uv is not None:
            options.update(uv=mesh.uv, face_uv=mesh.face_uv, texture=mesh.texture)
        frames = [face.vertices if name == "neutral" else expression(face, name, intensity) for name in expressions]
        frames, faces_with_mouth, options = frames_with_interior(np.stack(frames), face.faces, options)
        rows.append([render_mesh(frame, faces_with_mouth, **options) for frame in frames])
    return contact_sheet(rows, row_labels=list(faces), col_labels=list(expressions))


def landmark_error_sheet(vertices: ArrayLike, faces: ArrayLike, points: ArrayLike,
                         errors_by_label: dict[str, ArrayLike], *, size: int = 384, yaw_deg: float = 0.0,
                         **render_options) -> NDArray[np.uint8]:
    """One render of the face per entry of `errors_by_label` ({label: (k,) mm}), the landmarks
    `points` (k, 3) mm drawn coloured and sized by that error (one colour scale for all)."""
    from facereg.render.overlay import render_landmark_errors

    finite = [np.asarray(e, dtype=np.float64) for e in errors_by_label.values()]
    vmax = max([5.0] + [float(np.nanmax(e)) for e in finite if np.isfinite(e).any()])
    row = [render_landmark_errors(vertices, faces, points, errors, vmax_mm=vmax, size=size, yaw_deg=yaw_deg,
                                  **render_options) for errors in errors_by_label.values()]
    return contact_sheet([row], col_labels=list(errors_by_label))


def animation_video(path: str | os.PathLike, animation: MorphAnimation, *, fps: float = 25.0, size: int = 320,
                    yaw_deg: float = 0.0, progress=None) -> Path:
    """Render a MorphAnimation's weight animation to an .mp4 or .gif (one camera for all frames).

    The keyframed weights are resampled at `fps` (linear between keyframes, as glTF plays them).
    `progress(done, total)` is called after each frame.
    """
    if animation.times_s is None or animation.weights is None or not len(animation.target_names):
        frames = animation.vertices[None]
    else:
        weights = sample_morph_animation(animation.times_s, animation.weights, fps=fps)
        frames = frames_from_weights(animation.vertices, animation.displacements, weights)
    size = max(16, size // 16 * 16)     # video codecs want sizes divisible by 16
    images = render_sequence(frames, animation.faces, yaw_deg=yaw_deg, progress=progress,
                             **_animation_options(animation, size))
    return write_video(path, images, fps=fps)


def rig_sheet(neutral: ArrayLike, faces: ArrayLike, names: Sequence[str], displacements: ArrayLike, *,
              columns: int = 8, size: int = 160, yaw_deg: float = 0.0, uv: ArrayLike | None = None,
              face_uv: ArrayLike | None = None, texture: ArrayLike | None = None) -> NDArray[np.uint8]:
    """The neutral and every blendshape at weight 1, one labelled cell each, `columns` per row.

    One camera frames all shapes (so motions compare across cells); ``neutral`` is the first cell.
    """
    from PIL import Image, ImageDraw

    from facereg.render.raster import _font

    neutral = np.asarray(neutral, dtype=np.float64)
    displacements = np.asarray(displacements, dtype=np.float64)
    frames = np.concatenate([neutral[None], neutral[None] + displacements])
    frames, faces, options = frames_with_interior(frames, faces, _options(size, uv, face_uv, texture))
    images = render_sequence(frames, faces, yaw_deg=yaw_deg, **options)
    labels = ["neutral", *names]
    font = _font(max(10, size // 12))
    cells = []
    for image, label in zip(images, labels):
        picture = Image.fromarray(image)
        ImageDraw.Draw(picture).text((4, 2), label, fill=(20, 20, 20), font=font)
        cells.append(np.asarray(picture))
    rows = [cells[i:i + columns] for i in range(0, len(cells), columns)]
    return contact_sheet(rows, padding=4)


__all__ = ["animation_video", "caricature_sheet", "interpolation_sheet", "rig_sheet", "transfer_sheet"]
