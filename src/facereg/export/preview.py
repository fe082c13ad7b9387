"""Render a mesh or GLB file to a picture or video: what `facereg render` calls.

In export (above render) because it reads animated GLBs through facereg.export.gltf."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facereg.animation import frames_from_weights, sample_morph_animation
from facereg.errors import FaceRegError
from facereg.io import load_mesh
from facereg.render.raster import render_mesh, render_sequence, rich_progress, save_png, turntable, write_video


def parse_weights(text: str, target_names: list[str], *, path: Path | None = None) -> np.ndarray:
    """(t,) morph weights from ``"joy=1,surprise=0.5"`` (unnamed targets stay 0) or ``"1,0.5"`` (one
    value per target, in the file's order)."""
    items = [item.strip() for item in text.split(",") if item.strip()]
    names = ", ".join(target_names) or "none"
    weights = np.zeros(len(target_names))
    if not items:
        raise FaceRegError(f"--weights {text!r} is empty; give name=value pairs ({names})", path=path)
    named = all("=" in item for item in items)
    if not named and any("=" in item for item in items):
        raise FaceRegError(f"--weights {text!r} mixes name=value and plain values; use one form", path=path)
    if not named and len(items) != len(target_names):
        raise FaceRegError(f"--weights has {len(items)} values for {len(target_names)} morph targets "
                           f"({names}); give one per target or name=value pairs", path=path)
    for index, item in enumerate(items):
        name, _, value = item.rpartition("=") if named else (None, None, item)
        try:
            number = float(value)
        except ValueError:
            number = float("nan")
        if not np.isfinite(number) or abs(number) > 100:
            raise FaceRegError(f"bad --weights value {item!r}: need a finite number in [-100, 100]", path=path)
        if named:
            if name.strip() not in target_names:
                raise FaceRegError(f"--weights: no morph target {name.strip()!r}; the file has {names}", path=path)
            index = target_names.index(name.strip())
        weights[index] = number
    return weights


def pose_weights(morphs, *, time_s: float | None = None, frame: int | None = None,
                 weights: str | None = None, path: Path | None = None) -> np.ndarray | None:
    """(t,) morph weights of one pose of a GLB picked by `time_s` (seconds into its animation,
    interpolated LINEARly as glTF plays it), `frame` (its keyframe index, from 0) or `weights`
    (:func:`parse_weights`); None when no pose is asked for."""
    given = [flag for flag, value in (("--time", time_s), ("--frame", frame), ("--weights", weights))
             if value is not None]
    if not given:
        return None
    if len(given) > 1:
        raise FaceRegError(f"give one of {' / '.join(given)}, not several")
    if morphs is None or not len(morphs.target_names):
        raise FaceRegError(f"{given[0]} poses the morph targets of an animated .glb; this input has none",
                           path=path)
    if weights is not None:
        return parse_weights(weights, list(morphs.target_names), path=path)
    if morphs.times_s is None:
        raise FaceRegError(f"{given[0]} needs an animation, and this .glb has none; use --weights", path=path)
    if frame is not None:
        if frame >= len(morphs.times_s):
            raise FaceRegError(f"--frame {frame}: the animation has {len(morphs.times_s)} keyframes "
                               f"(0 to {len(morphs.times_s) - 1})", path=path)
        return morphs.weights[frame].copy()
    end = float(morphs.times_s[-1])
    if time_s > end + 1e-6:
        raise FaceRegError(f"--time {time_s:g}: the animation lasts {end:g} s", path=path)
    return np.array([np.interp(time_s, morphs.times_s, morphs.weights[:, j])
                     for j in range(morphs.weights.shape[1])])


def render_file(input_path: Path, output: Path, *, yaw_deg: float = 0.0, pitch_deg: float = 0.0,
                size: int = 512, frame_count: int = 36, fps: float = 24.0, turntable_video: bool = False,
                antialias: int = 2, unit: str | None = None, time_s: float | None = None,
                frame: int | None = None, weights: str | None = None, console=None) -> Path:
    """Render `input_path` to `output` (.png still; .gif/.mp4 turntable or GLB morph animation).

    `time_s`, `frame` or `weights` pose an animated GLB (see :func:`pose_weights`): a .png shows
    that pose, a .gif/.mp4 a turntable of it. Without them a .png shows the rest pose.
    """
    input_path, output = Path(input_path), Path(output)
    suffix = output.suffix.lower()
    if suffix not in (".png", ".gif", ".mp4"):
        raise FaceRegError(f"unsupported output {output.suffix!r}; use .png, .gif or .mp4", path=output)
    morphs = None
    if input_path.suffix.lower() == ".glb" and input_path.is_file():
        from facereg.export.gltf import read_glb_morphs

        morphs = read_glb_morphs(input_path)
    pose = pose_weights(morphs, time_s=time_s, frame=frame, weights=weights, path=input_path)
    if morphs is not None:
        vertices, faces = morphs.vertices, morphs.faces
        if pose is not None:
            vertices = frames_from_weights(vertices, morphs.displacements, pose)[0]
        options = dict(uv=morphs.uv, texture=morphs.texture, size=size, antialias=antialias)
    else:
        mesh = load_mesh(input_path, unit=unit)
        vertices, faces = mesh.vertices, mesh.faces
        options = dict(uv=mesh.uv, face_uv=mesh.face_uv, texture=mesh.texture,
                       vertex_colors=None if mesh.colors_are_false else mesh.vertex_colors,
                       size=size, antialias=antialias)
    if suffix == ".png":
        save_png(output, render_mesh(vertices, faces, yaw_deg=yaw_deg, pitch_deg=pitch_deg, **options))
        return output
    animated = morphs is not None and morphs.times_s is not None and len(morphs.target_names)
    with rich_progress("Rendering", console=console) as progress:
        if animated and not turntable_video and pose is None:
            weights = sample_morph_animation(morphs.times_s, morphs.weights, fps=fps)
            frames = frames_from_weights(vertices, morphs.displacements, weights)
            images = render_sequence(frames, faces, yaw_deg=yaw_deg, pitch_deg=pitch_deg,
                                     progress=progress, **options)
        else:
            images = turntable(vertices, faces, frame_count=frame_count, yaw_start_deg=yaw_deg,
                               pitch_deg=pitch_deg, progress=progress, **options)
    write_video(output, images, fps=fps)
    return output
