"""Write an MPEG-4 animation (morph targets with animated weights) as GLB or MP4."""

from __future__ import annotations

from pathlib import Path

from facereg.errors import FaceRegError
from facereg.export.frame import check_frame, in_frame
from facereg.export.gltf import write_glb
from facereg.export.interior import with_interior
from facereg.registration.interior import frames_with_interior
from facereg.render.raster import render_sequence, write_video


def _amplitude_extras(animation) -> dict:
    """``mesh.extras.targetAmplitudes``: per morph target, the FAP and its values (FAPU) at weight 0
    ("from") and weight 1 ("to"), so a player can turn weights back into FAP values."""
    amplitudes = getattr(animation, "amplitudes", None) or {}
    return {"targetAmplitudes": {name: {"fap": int(a["fap"]), "from": float(a["from"]), "to": float(a["to"])}
                                 for name, a in amplitudes.items()}} if amplitudes else {}


def write_mpeg4_animation(path: Path | str, animation, *, size: int = 512, progress=None,
                          frame: str = "head", mouth: bool = True, base_name: str = "base_ibug68") -> Path:
    """Write a :class:`facereg.mpeg4.animate.Mpeg4Animation` by extension: .glb (one morph target per
    used FAP named ``FAP_03_open_jaw``, weights in [-1, 1] animated per frame, amplitudes in
    ``mesh.extras.targetAmplitudes``) or .mp4/.gif (rendered frames).

    `frame` "head" writes the GLB in the head frame (+y up, looking +z, origin between the eyes:
    :mod:`facereg.export.frame`), "scan" in the face's own frame; videos are framed by the renderer.
    With `mouth` a registered face (topology of `base_name`) gets its mouth bag
    (:mod:`facereg.export.interior`) in the GLB and in the video frames."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".glb":
        check_frame(frame)
        arguments = dict(vertices=animation.vertices, faces=animation.faces, morph_targets=animation.targets,
                         **animation.texture)
        if mouth:
            arguments = with_interior(arguments, base_name)
        matrix = getattr(animation, "to_head", None) if frame == "head" else None
        write_glb(path, **in_frame(arguments, matrix), animation=(animation.times_s, animation.weights),
                  name=animation.name, animation_name=animation.name, extras=_amplitude_extras(animation))
    elif suffix in (".mp4", ".gif"):
        frames, faces, texture = animation.frames(), animation.faces, dict(animation.texture)
        if mouth and base_name is not None:
            frames, faces, texture = frames_with_interior(frames, faces, texture, base_names=(base_name,))
        frames = render_sequence(frames, faces, size=size, progress=progress, **texture)
        write_video(path, frames, fps=animation.frame_rate)
    else:
        raise FaceRegError(f"output must be .glb, .mp4 or .gif, got {path.name!r}", path=path)
    return path
