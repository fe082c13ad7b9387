"""Render a mesh or GLB file to a picture or video: what `facereg render` calls.

In export (above render) because it reads animated GLBs through facereg.export.gltf."""

from __future__ import annotations

from pathlib import Path

from facereg.animation import frames_from_weights, sample_morph_animation
from facereg.errors import FaceRegError
from facereg.io import load_mesh
from facereg.render.raster import render_mesh, render_sequence, rich_progress, save_png, turntable, write_video


def render_file(input_path: Path, output: Path, *, yaw_deg: float = 0.0, pitch_deg: float = 0.0,
                size: int = 512, frame_count: int = 36, fps: float = 24.0, turntable_video: bool = False,
                antialias: int = 2, unit: str | None = None, console=None) -> Path:
    """Render `input_path` to `output` (.png still; .gif/.mp4 turntable or GLB morph animation)."""
    input_path, output = Path(input_path), Path(output)
    suffix = output.suffix.lower()
    if suffix not in (".png", ".gif", ".mp4"):
        raise FaceRegError(f"unsupported output {output.suffix!r}; use .png, .gif or .mp4", path=output)
    morphs = None
    if input_path.suffix.lower() == ".glb" and input_path.is_file():
        from facereg.export.gltf import read_glb_morphs

        morphs = read_glb_morphs(input_path)
    if morphs is not None:
        vertices, faces = morphs.vertices, morphs.faces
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
        if animated and not turntable_video:
            weights = sample_morph_animation(morphs.times_s, morphs.weights, fps=fps)
            frames = frames_from_weights(vertices, morphs.displacements, weights)
            images = render_sequence(frames, faces, yaw_deg=yaw_deg, pitch_deg=pitch_deg,
                                     progress=progress, **options)
        else:
            images = turntable(vertices, faces, frame_count=frame_count, yaw_start_deg=yaw_deg,
                               pitch_deg=pitch_deg, progress=progress, **options)
    write_video(output, images, fps=fps)
    return output
