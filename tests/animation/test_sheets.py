"""Contact sheets and videos of animations (facereg.render.sheets): sizes, and that the pictures change."""

from __future__ import annotations

import numpy as np

from facereg.animation import MorphAnimation, sequence_weights
from facereg.render.sheets import animation_video, caricature_sheet, interpolation_sheet, transfer_sheet


def _animation(sphere, helpers, scale=1.0):
    vertices, faces = sphere
    vertices = vertices * scale
    targets = np.stack([helpers.bump(vertices, (0, 0, 80 * scale), 50.0, (0, 0, 25)),
                        helpers.bump(vertices, (0, -80 * scale, 0), 50.0, (0, -20, 10))])
    keys = sequence_weights(["neutral", "a", "neutral", "b"], fps=10, hold_s=0.1, transition_s=0.2)
    return MorphAnimation(vertices, faces, ["a", "b"], targets, keys.times_s, keys.weights, name="p")


def test_sheets_have_one_cell_per_pose_and_show_the_motion(sphere, helpers, tmp_path):
    animation = _animation(sphere, helpers)
    sheet = interpolation_sheet(animation, steps=3, size=64)
    assert sheet.ndim == 3 and sheet.shape[1] > 3 * 64 and sheet.shape[0] > 2 * 64
    other = transfer_sheet(animation, [_animation(sphere, helpers, 1.2)], labels=["q"], size=48)
    assert other.shape[1] > 3 * 48 and other.shape[0] > 2 * 48
    vertices, faces = sphere
    still = caricature_sheet(vertices, vertices, faces, factors=(0, 1), size=48)
    moved = caricature_sheet(vertices + animation.displacements[0], vertices, faces, factors=(0, 1), size=48)
    assert still.shape == moved.shape and np.abs(still.astype(int) - moved).sum() > 0
    path = animation_video(tmp_path / "a.gif", animation, fps=10, size=48)
    assert path.stat().st_size > 0
