"""Keyframe interpolation: endpoints are the keyposes, weights blend in between; GLB round trip."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.animation import (animate_person, default_sequence, displacement_matrices, frames_from_weights,
                               sequence_weights)
from facereg.errors import DatasetError
from facereg.geometry import transform_points


@pytest.mark.parametrize("ease", ["linear", "ease-in-out"])
def test_keyposes_are_hit_exactly(sphere, ease):
    vertices, _ = sphere
    rng = np.random.default_rng(3)
    poses = {"joy": vertices + rng.normal(0, 2, vertices.shape), "surprise": vertices + rng.normal(0, 2, vertices.shape)}
    sequence = ["neutral", "joy", "neutral", "surprise", "joy"]
    keys = sequence_weights(sequence, fps=24, hold_s=0.3, transition_s=0.45, ease=ease, targets=["joy", "surprise"])
    frames = frames_from_weights(vertices, displacement_matrices(vertices, np.stack(list(poses.values()))),
                                 keys.weights)
    assert np.all(np.diff(keys.times_s) > 1e-6)
    assert keys.times_s[0] == 0.0 and np.isclose(keys.times_s[-1], 5 * 0.3 + 4 * 0.45)
    # Start and end of every hold: exactly the keypose's weights, and its vertices.
    for index, name in enumerate(sequence):
        start = index * (0.3 + 0.45)
        for t in (start, start + 0.3):
            row = int(np.argmin(np.abs(keys.times_s - t)))
            assert abs(keys.times_s[row] - t) < 1e-9
            expected = vertices if name == "neutral" else poses[name]
            assert np.abs(frames[row] - expected).max() < 1e-12
    assert np.array_equal(frames[0], vertices)
    assert np.abs(frames[-1] - poses["joy"]).max() < 1e-12
    assert keys.weights.min() >= 0 and keys.weights.sum(axis=1).max() <= 1 + 1e-12


def test_ease_in_out_has_zero_speed_at_keyposes():
    linear = sequence_weights(["neutral", "joy"], fps=1000, hold_s=0.0, transition_s=1.0)
    eased = sequence_weights(["neutral", "joy"], fps=1000, hold_s=0.0, transition_s=1.0, ease="ease-in-out")
    assert np.allclose(linear.weights[:, 0], linear.times_s)
    assert eased.weights[1, 0] < 1e-5 and eased.weights[-2, 0] > 1 - 1e-5
    assert np.isclose(eased.weights[500, 0], 0.5)


def test_bad_sequences():
    with pytest.raises(ValueError, match="at least one"):
        sequence_weights([])
    with pytest.raises(ValueError, match="ease"):
        sequence_weights(["neutral", "joy"], ease="bounce")
    with pytest.raises(ValueError, match="not targets"):
        sequence_weights(["neutral", "joy"], targets=["fear"])


def test_animate_person_aligns_and_round_trips_through_glb(sphere, helpers, tmp_path):
    vertices, faces = sphere
    rng = np.random.default_rng(11)
    truth = {"joy": vertices + helpers.bump(vertices, (0, -80, 0), 50.0, (0, 3, 8)),
             "surprise": vertices + helpers.bump(vertices, (0, 0, 80), 40.0, (0, 6, 2))}
    scans = {"neutral": vertices, **{k: transform_points(v, helpers.pose(rng)) for k, v in truth.items()}}
    root = helpers.registered(tmp_path / "reg", faces, {"p1": scans, "p2": {"neutral": vertices}})
    animation = animate_person(root, "p1", fps=10, hold_s=0.2, transition_s=0.3)
    assert animation.target_names == ["joy", "surprise"]
    for name in truth:
        assert np.abs(animation.target(name) - truth[name]).max() < 0.02
    assert np.array_equal(animation.frames()[0], vertices)
    assert default_sequence(["neutral", "joy", "surprise"]) == ["neutral", "joy", "neutral", "surprise", "neutral"]
    with pytest.raises(DatasetError, match="no registered 'fear'"):
        animate_person(root, "p1", sequence=["neutral", "fear"])
    with pytest.raises(DatasetError, match="no person 'p9'"):
        animate_person(root, "p9")
    gltf = pytest.importorskip("facereg.export.gltf")
    out = tmp_path / "p1.glb"
    info = gltf.write_glb(out, **animation.glb_arguments())
    assert info.target_names == ["joy", "surprise"]
    back = gltf.read_glb_morphs(out)
    assert back.displacements.shape == (2, len(vertices), 3)
    assert np.allclose(back.weights, animation.weights, atol=1e-6)
    assert np.abs(back.vertices + back.displacements[0] - truth["joy"]).max() < 0.02
