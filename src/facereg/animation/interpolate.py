"""Animation by linear interpolation of registered expressions (paper section IV, figure 9).

Every registered expression k of a person gives a displacement matrix ``M^k = V_k - V_0`` (n, 3)
after it is aligned rigidly to the neutral V_0 (:mod:`facereg.animation.align`). A frame is
``V_0 + sum_k w_k M^k``; a keyframe sequence (neutral -> joy -> neutral -> ...) holds each keypose
and blends the weights between consecutive ones, linearly or with an ease-in/ease-out curve. At a
hold the weights are exactly one-hot, so the frame is the keypose (up to float rounding).

The result is a :class:`MorphAnimation`: the neutral mesh, one morph target per expression and the
weights over time, which is what a glTF file with morph targets stores
(``facereg.export.gltf.write_glb(path, **animation.glb_arguments())``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facereg._validate import as_points
from facereg.animation.person import NEUTRAL, person_from_dataset, person_motion
from facereg.errors import DatasetError

EASES = ("linear", "ease-in-out")


class Keyframes(NamedTuple):
    """Sampled morph weights of a keyframe sequence."""

    times_s: NDArray[np.float64]   # (f,) strictly increasing, from 0
    weights: NDArray[np.float64]   # (f, t) one column per target, in `targets` order


class MorphAnimation(NamedTuple):
    """A neutral mesh with named morph targets and a weight animation (arrays, mm)."""

    vertices: NDArray[np.float64]             # (n, 3) neutral, mm
    faces: NDArray[np.int64]                  # (m, 3)
    target_names: list[str]
    displacements: NDArray[np.float64]        # (t, n, 3) mm, one per target
    times_s: NDArray[np.float64] | None       # (f,) or None for no animation
    weights: NDArray[np.float64] | None       # (f, t)
    uv: NDArray[np.float64] | None = None     # per-corner UVs (with face_uv) into `texture`
    face_uv: NDArray[np.int64] | None = None
    texture: NDArray[np.uint8] | None = None
    name: str = "face"

    def frames(self) -> NDArray[np.float64]:
        """(f, n, 3) vertex positions at every keyframe time, mm."""
        if self.weights is None:
            return self.vertices[None].copy()
        return frames_from_weights(self.vertices, self.displacements, self.weights)

    def target(self, name: str) -> NDArray[np.float64]:
        """(n, 3) positions of the full target `name` (weight 1), mm."""
        return self.vertices + self.displacements[self.target_names.index(name)]

    def glb_arguments(self) -> dict:
        """Keyword arguments for ``facereg.export.gltf.write_glb(path, **...)``."""
        arguments = dict(vertices=self.vertices, faces=self.faces, name=self.name,
                         morph_targets=dict(zip(self.target_names, self.displacements)))
        if self.times_s is not None and len(self.target_names):
            arguments["animation"] = (self.times_s, self.weights)
        if self.uv is not None and self.face_uv is not None:
            arguments.update(uv=self.uv, face_uv=self.face_uv, texture=self.texture)
        return arguments


def displacement_matrices(neutral: ArrayLike, expressions: ArrayLike) -> NDArray[np.float64]:
    """(k, n, 3) displacements ``M^k = V_k - V_0`` of expressions (k, n, 3) from the neutral (n, 3), mm.

    The expressions must already be in the neutral's frame (:func:`~facereg.animation.align.align_expressions`).
    """
    neutral = as_points(neutral, name="neutral")
    expressions = np.asarray(expressions, dtype=np.float64)
    if expressions.ndim == 2:
        expressions = expressions[None]
    if expressions.shape[1:] != neutral.shape:
        raise ValueError(f"expressions must have shape (k, {len(neutral)}, 3), got {expressions.shape}")
    return expressions - neutral[None]


def _ease(u: NDArray, ease: str) -> NDArray[np.float64]:
    if ease == "linear":
        return u
    if ease == "ease-in-out":   # smoothstep: zero velocity at both keyposes
        return u * u * (3.0 - 2.0 * u)
    raise ValueError(f"ease must be one of {EASES}, got {ease!r}")


def sequence_targets(sequence: Sequence[str], *, neutral: str = NEUTRAL) -> list[str]:
    """The morph targets a sequence uses: its non-neutral names in order of first appearance."""
    return list(dict.fromkeys(name for name in sequence if name != neutral))


def sequence_weights(sequence: Sequence[str], *, fps: float = 30.0, hold_s: float = 0.5,
                     transition_s: float = 0.5, ease: str = "linear", targets: Sequence[str] | None = None,
                     neutral: str = NEUTRAL) -> Keyframes:
    """Morph weights over time for a keyframe sequence such as ``['neutral', 'joy', 'neutral']``.

    Each keypose is held for `hold_s` and followed by a `transition_s` blend to the next one. The
    timeline is sampled at `fps`; the start and end of every hold and transition are always
    samples too, so the weights there are exactly the keyposes' (one-hot; all zero at neutral).

    Parameters
    ----------
    sequence : sequence of str
        Keypose names; `neutral` means all weights zero.
    fps : float
        Samples per second.
    hold_s, transition_s : float
        Seconds each keypose is held, and each blend lasts (>= 0, not both 0 with several keyposes).
    ease : {"linear", "ease-in-out"}
        Blend curve: linear, or smoothstep ``3u^2 - 2u^3`` (zero speed at the keyposes).
    targets : sequence of str, optional
        Column order of the weights; default :func:`sequence_targets` of the sequence.

    Returns
    -------
    Keyframes
        ``times_s`` (f,) and ``weights`` (f, len(targets)).
    """
    sequence = list(sequence)
    if not sequence:
        raise ValueError("sequence must name at least one keypose")
    if fps <= 0 or hold_s < 0 or transition_s < 0:
        raise ValueError("fps must be > 0 and hold_s, transition_s >= 0")
    if ease not in EASES:
        raise ValueError(f"ease must be one of {EASES}, got {ease!r}")
    targets = sequence_targets(sequence, neutral=neutral) if targets is None else list(targets)
    missing = [name for name in sequence if name != neutral and name not in targets]
    if missing:
        raise ValueError(f"sequence names {missing} that are not targets {targets}")
    one_hot = np.zeros((len(sequence), len(targets)))
    for row, name in enumerate(sequence):
        if name != neutral:
            one_hot[row, targets.index(name)] = 1.0
    # Segment boundaries: [hold_0, transition_0, hold_1, ...]; the keypose index at each boundary.
    lengths = [hold_s] + [value for _ in sequence[1:] for value in (transition_s, hold_s)]
    bounds = np.concatenate([[0.0], np.cumsum(lengths)])
    duration = float(bounds[-1])
    if duration <= 0:
        if len(sequence) > 1:
            raise ValueError("hold_s and transition_s are both 0: the keyposes have no time")
        return Keyframes(np.zeros(1), one_hot[:1].copy())
    grid = np.arange(int(np.floor(duration * fps + 1e-9)) + 1) / fps
    # Grid samples within a microsecond of a boundary would be near-duplicate keyframes: drop them.
    near_bound = np.abs(grid[:, None] - bounds[None, :]).min(axis=1) < 1e-6
    times = np.unique(np.concatenate([grid[~near_bound & (grid < duration)], bounds]))
    # Which segment every time falls in: even segments are holds, odd ones transitions.
    segment = np.clip(np.searchsorted(bounds, times, side="right") - 1, 0, len(lengths) - 1)
    start = bounds[segment]
    span = np.asarray(lengths)[segment]
    u = np.divide(times - start, span, out=np.zeros_like(times), where=span > 0)
    u = np.clip(u, 0.0, 1.0)
    before = segment // 2                           # keypose that starts the segment
    after = np.minimum(before + segment % 2, len(sequence) - 1)
    s = np.where(segment % 2 == 1, _ease(u, ease), 0.0)[:, None]
    weights = one_hot[before] * (1.0 - s) + one_hot[after] * s
    # Boundaries exactly: keypose rows, not a blend evaluated at u = 1 (which would be exact
    # anyway for these curves, but only up to rounding).
    # Boundary b (first of equal ones) ends hold b // 2 or starts it: keypose b // 2.
    at_key = np.isin(times, bounds)
    key_index = np.clip(np.searchsorted(bounds, times, side="left") // 2, 0, len(sequence) - 1)
    weights[at_key] = one_hot[key_index[at_key]]
    return Keyframes(times, weights)


def frames_from_weights(neutral: ArrayLike, displacements: ArrayLike, weights: ArrayLike) -> NDArray[np.float64]:
    """(f, n, 3) frames ``V_0 + sum_k w_fk M^k`` for weights (f, t) and displacements (t, n, 3), mm."""
    neutral = as_points(neutral, name="neutral")
    displacements = np.asarray(displacements, dtype=np.float64).reshape(-1, len(neutral), 3)
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim == 1:
        weights = weights[None]
    if weights.shape[1] != len(displacements):
        raise ValueError(f"weights must have {len(displacements)} columns, got {weights.shape}")
    frames = np.tensordot(weights, displacements, axes=1)
    frames += neutral[None]
    return frames


def sample_morph_animation(times_s: ArrayLike, weights: ArrayLike, *, fps: float) -> NDArray[np.float64]:
    """(k, t) morph weights at `fps` over the animation, linearly interpolated between keyframes
    (as glTF plays them): keyframe times `times_s` (f,) s and keyframe weights `weights` (f, t)."""
    times_s, weights = np.asarray(times_s), np.asarray(weights)
    count = max(2, int(np.floor((times_s[-1] - times_s[0]) * fps)) + 1)
    frame_times = times_s[0] + np.arange(count) / fps
    return np.stack([np.interp(frame_times, times_s, weights[:, j]) for j in range(weights.shape[1])], axis=1)


def default_sequence(expressions: Sequence[str], *, neutral: str = NEUTRAL) -> list[str]:
    """neutral, e_1, neutral, e_2, ..., neutral: every expression once, from and back to neutral."""
    sequence = [neutral]
    for name in expressions:
        if name != neutral:
            sequence += [name, neutral]
    return sequence


def animate_person(registered_dir, person: str, *, sequence: Sequence[str] | None = None,
                   fps: float = 30.0, hold_s: float = 0.5, transition_s: float = 0.5, ease: str = "linear",
                   mask: ArrayLike | None = None, fill: bool = True) -> MorphAnimation:
    """Interpolation animation of one person of a registered dataset (paper figure 9).

    Every expression of `person` is aligned rigidly to the neutral on its stable region
    (:func:`~facereg.animation.align.align_expressions`; vertices off the scan weigh 0), its
    displacement matrix becomes a morph target, with the displacements of vertices off the scan
    filled from their neighbours (:mod:`facereg.animation.reliability`), and the weights follow
    :func:`sequence_weights`.

    Parameters
    ----------
    registered_dir : path or RegisteredDataset
        Registered-dataset folder (:func:`facereg.registration.dataset.open_registered`).
    person : str
        Subject folder name.
    sequence : sequence of str, optional
        Keyposes; default neutral, e_1, neutral, e_2, ..., neutral over all the person's expressions.
    fps, hold_s, transition_s, ease
        See :func:`sequence_weights`.
    mask : (n,) bool or float, optional
        Stable region for the alignment; default from vertex motion statistics.
    fill : bool
        Fill the displacements of vertices off the scan (status OUTSIDE in the sidecars).

    Returns
    -------
    MorphAnimation
        In the neutral's frame, with the neutral's shared UVs and baked texture when its .obj is
        present. Write it with ``write_glb(out, **animation.glb_arguments())`` and, for an OBJ
        sequence, ``write_obj_sequence(folder, animation.frames(), animation.faces, uv=..., face_uv=..., texture=...)``.

    Raises
    ------
    DatasetError
        The person, the neutral or an expression of the sequence is missing.
    """
    everything = person_from_dataset(registered_dir, person)
    available = [NEUTRAL, *everything.names]
    sequence = default_sequence(available) if sequence is None else list(sequence)
    unknown = [name for name in sequence if name not in available]
    if unknown:
        raise DatasetError(f"{person} has no registered {', '.join(map(repr, unknown))}; it has "
                           f"{', '.join(available)}")
    targets = sequence_targets(sequence)
    rows = [everything.names.index(name) for name in targets]
    chosen = everything._replace(names=targets, vertices=everything.vertices[rows],
                                 statuses=[everything.statuses[i] for i in rows])
    motion = person_motion(chosen, mask=mask, fill=fill)
    neutral_mesh = everything.neutral
    keyframes = sequence_weights(sequence, fps=fps, hold_s=hold_s, transition_s=transition_s, ease=ease,
                                 targets=targets)
    return MorphAnimation(np.array(neutral_mesh.vertices), np.array(neutral_mesh.faces), targets,
                          motion.displacements, keyframes.times_s, keyframes.weights, neutral_mesh.uv,
                          neutral_mesh.face_uv, neutral_mesh.texture, name=person)
