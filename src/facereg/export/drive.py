"""Drive a blendshape rig GLB with an ARKit take: a GLB with the animation, or a rendered MP4.

The rig is any GLB whose morph targets carry ARKit names (``facereg rig`` writes one; Blender's and
three.js's ``mesh.extras.targetNames`` convention, either ARKit spelling, or ICT's names) and the
take a Live Link Face CSV or a JSON list of frames (:mod:`facereg.animation.arkit`). The take is
resampled to `fps`; weights of names the rig lacks (``tongueOut`` on an ICT rig) are dropped and
reported. Head rotations (``HeadYaw/HeadPitch/HeadRoll``, radians) become the node's rotation track
in the GLB and rotate the face about the rig's origin in the video: yaw about +y, pitch about +x,
roll about +z, ``R = Rz(roll) Ry(yaw) Rx(pitch)``, applied about the rig's origin (the head frame's
origin between the eyes for a ``facereg rig`` GLB written with ``--frame head``). Eye rotations are
read but not applied: the rig has no separate eyeballs (the eyeLook shapes carry gaze).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from facereg.animation.arkit import Take, canonical_name, read_take, resample_take
from facereg.errors import FaceRegError, InputFileError
from facereg.export.gltf import GlbMorphs, read_glb_morphs, write_glb

OUTPUT_SUFFIXES = (".glb", ".mp4", ".gif")


def head_rotations(yaw: NDArray, pitch: NDArray, roll: NDArray) -> NDArray[np.float64]:
    """(f, 3, 3) ``Rz(roll) Ry(yaw) Rx(pitch)`` from angles in radians."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    one, zero = np.ones_like(yaw), np.zeros_like(yaw)
    ry = np.stack([np.stack([cy, zero, sy], -1), np.stack([zero, one, zero], -1), np.stack([-sy, zero, cy], -1)], -2)
    rx = np.stack([np.stack([one, zero, zero], -1), np.stack([zero, cp, -sp], -1), np.stack([zero, sp, cp], -1)], -2)
    rz = np.stack([np.stack([cr, -sr, zero], -1), np.stack([sr, cr, zero], -1), np.stack([zero, zero, one], -1)], -2)
    return rz @ ry @ rx


def quaternions(rotations: NDArray) -> NDArray[np.float64]:
    """(f, 4) unit quaternions ``x, y, z, w`` of rotation matrices (f, 3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotations).as_quat()


@dataclass(frozen=True, eq=False)
class DrivenRig:
    """A rig and the take's weights for its targets, sampled at `fps`.

    Attributes
    ----------
    rig : GlbMorphs
        The rig as read (mm).
    times_s : (f,) float64
    weights : (f, k) float64
        One column per rig target, in the rig's order.
    rotations : (f, 3, 3) float64 or None
        Head rotation per frame, None when the take has none.
    fps : float
    used : list of str
        Rig targets the take drives.
    dropped : list of str
        Take names the rig has no target for.
    """

    rig: GlbMorphs
    times_s: NDArray[np.float64]
    weights: NDArray[np.float64]
    rotations: NDArray[np.float64] | None
    fps: float
    used: list[str]
    dropped: list[str]

    @property
    def frame_count(self) -> int:
        return len(self.times_s)

    def frames(self) -> NDArray[np.float64]:
        """(f, n, 3) vertex positions per frame, mm, head rotation applied about the rig's origin."""
        frames = self.rig.vertices[None] + np.tensordot(self.weights, self.rig.displacements, axes=1)
        if self.rotations is not None:
            frames = frames @ np.swapaxes(self.rotations, 1, 2)
        return frames


def drive(rig_path: str | os.PathLike, take: Take | str | os.PathLike, *, fps: float = 30.0,
          take_fps: float | None = None, head: bool = True) -> DrivenRig:
    """Read a rig GLB and a take, resample the take to `fps` and map its names onto the rig's targets.

    Raises
    ------
    InputFileError
        Unreadable rig or take, a rig without morph targets, or no take name matching a target.
    """
    rig_path = Path(rig_path)
    if rig_path.suffix.lower() != ".glb":
        raise InputFileError(f"unsupported rig {rig_path.suffix or '(no extension)'!r}; give the .glb that "
                             "facereg rig wrote", path=rig_path)
    rig = read_glb_morphs(rig_path)
    if not rig.target_names:
        raise InputFileError("the GLB has no morph targets; make a rig with facereg rig", path=rig_path)
    if not isinstance(take, Take):
        take = read_take(take, fps=take_fps)
    if not (fps > 0 and np.isfinite(fps)):
        raise FaceRegError(f"--fps: must be positive, got {fps}")
    sampled = resample_take(take, fps)
    weights = sampled.weights_for(rig.target_names)
    driven_columns = np.abs(weights).max(axis=0) > 0 if len(weights) else np.zeros(len(rig.target_names), bool)
    rig_arkit = {canonical_name(n) or n[:-2] for n in rig.target_names}
    used = [n for n, on in zip(rig.target_names, driven_columns) if on or canonical_name(n) in set(take.names)]
    if not used:
        raise InputFileError(f"no blendshape of the take matches a morph target of the rig "
                             f"({', '.join(rig.target_names[:4])}, ...); name them after ARKit", path=rig_path)
    dropped = [n for n in take.names if n not in rig_arkit and np.abs(sampled.weights[:, sampled.names.index(n)]).max() > 0]
    rotations = None
    if head and {"HeadYaw", "HeadPitch", "HeadRoll"} <= set(sampled.rotations):
        r = sampled.rotations
        rotations = head_rotations(r["HeadYaw"], r["HeadPitch"], r["HeadRoll"])
    return DrivenRig(rig, sampled.times_s, weights, rotations, float(fps), used, dropped)


def write_driven(path: str | os.PathLike, driven: DrivenRig, *, size: int = 384, progress=None) -> Path:
    """Write a driven rig by extension: .glb (the rig + the weight animation and head rotation track)
    or .mp4/.gif (rendered at the take's `fps`, textured when the rig is)."""
    path = Path(path)
    suffix = path.suffix.lower()
    rig = driven.rig
    texture = dict(uv=rig.uv, texture=rig.texture) if rig.uv is not None and rig.texture is not None else {}
    if suffix == ".glb":
        rotation = (driven.times_s, quaternions(driven.rotations)) if driven.rotations is not None else None
        write_glb(path, vertices=rig.vertices, faces=rig.faces,
                  morph_targets=dict(zip(rig.target_names, rig.displacements)),
                  animation=(driven.times_s, driven.weights), rotation=rotation, name="face",
                  animation_name="take", **texture)
    elif suffix in (".mp4", ".gif"):
        from facereg.render.raster import render_sequence, write_video

        options = dict(size=max(16, size // 16 * 16), antialias=2)
        if texture:
            options.update(uv=rig.uv, face_uv=rig.faces, texture=rig.texture)
        images = render_sequence(driven.frames(), rig.faces, progress=progress, **options)
        write_video(path, images, fps=driven.fps)
    else:
        raise FaceRegError(f"unsupported output {path.suffix or '(no extension)'!r}; use .glb, .mp4 or .gif",
                           path=path)
    return path


__all__ = ["DrivenRig", "OUTPUT_SUFFIXES", "drive", "head_rotations", "quaternions", "write_driven"]
