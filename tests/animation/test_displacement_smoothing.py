"""Crease-aware smoothing of displacement fields: noise goes, creases, borders and truth stay."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from facereg.animation import caricature, exaggerate, transfer_displacements
from facereg.animation.smoothing import displacement_roughness, smooth_displacements, smoothing_operator
from facereg.geometry import transform_points
from facereg.io import load_mesh
from facereg.registration.quality import mesh_quality
from helpers import flat_grid


@pytest.fixture(scope="module")
def fine_sphere():
    """A finer face-sized sphere (2562 vertices, edge about 4.5 mm): vertices, faces."""
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=80.0)
    return np.array(mesh.vertices), np.array(mesh.faces, dtype=np.int64)


def _expressions(vertices, helpers):
    return np.stack([helpers.bump(vertices, (0, -80, 0), 50.0, (0, 4, 9)),
                     helpers.bump(vertices, (30, 40, 60), 35.0, (-3, 5, 2))])


def _jitter(vertices, rng, sigma_mm=0.4):
    """Registration-like noise: each vertex a little off, independently."""
    return np.random.default_rng(rng).normal(0.0, sigma_mm, vertices.shape)


def test_smoothing_removes_vertex_noise_and_keeps_a_smooth_motion(fine_sphere, helpers):
    vertices, faces = fine_sphere
    clean = _expressions(vertices, helpers)
    noisy = clean + np.stack([_jitter(vertices, k) for k in range(len(clean))])
    smoothed = smooth_displacements(noisy, vertices, faces)
    before = np.percentile(displacement_roughness(noisy, faces), 95)
    after = np.percentile(displacement_roughness(smoothed, faces), 95)
    assert after < 0.35 * before
    # closer to the clean motion than the noisy field was, and the clean motion itself barely moves
    error = lambda d: np.linalg.norm(d - clean, axis=2).mean()
    assert error(smoothed) < 0.5 * error(noisy)
    assert np.abs(smooth_displacements(clean, vertices, faces) - clean).max() < 0.15
    assert np.array_equal(smooth_displacements(noisy, vertices, faces, steps=0), noisy)


def test_a_step_across_a_crease_is_kept():
    # A sheet folded by 90 degrees along x = 0; the two halves move differently (a lip line).
    vertices, faces = flat_grid(21, 100.0)
    folded = vertices.copy()
    right = vertices[:, 0] > 1e-9
    folded[right, 2] = -vertices[right, 0]
    folded[right, 0] = 0.0
    field = np.zeros_like(vertices)
    field[right] = [0.0, 3.0, 0.0]
    kept = smooth_displacements(field, folded, faces)
    blurred = smooth_displacements(field, folded, faces, crease_deg=1e4)   # crease-blind
    # The vertices on the fold line take a value in between; off it, the motion leaks little.
    off = ~np.isclose(vertices[:, 0], 0.0)
    assert np.abs(kept - field)[off].sum() < 0.15 * np.abs(blurred - field)[off].sum()
    farther = np.abs(vertices[:, 0]) > 6.0                   # two edges or more off the fold
    assert np.abs(kept - field)[farther].max() < 0.1 < np.abs(blurred - field)[farther].max()


def test_border_vertices_average_along_the_border_only():
    vertices, faces = flat_grid(15, 100.0)
    field = np.zeros_like(vertices)
    border = (np.abs(vertices[:, 0]) > 49.9) | (np.abs(vertices[:, 1]) > 49.9)
    field[border] = [0.0, 0.0, 2.0]          # the rim (a mouth opening's edge) moves as one
    smoothed = smooth_displacements(field, vertices, faces)
    assert np.allclose(smoothed[border], field[border])
    operator = smoothing_operator(vertices, faces)
    assert np.allclose(np.asarray(operator.sum(axis=1)).ravel(), 1.0)


@pytest.mark.parametrize("method", ["plain", "scaled", "deformation"])
def test_smoothed_transfer_is_less_rough_and_not_farther_from_the_truth(fine_sphere, helpers, method):
    vertices, faces = fine_sphere
    clean = _expressions(vertices, helpers)
    noisy = clean + np.stack([_jitter(vertices, 10 + k) for k in range(len(clean))])
    pose = helpers.pose(3, angle_rad=0.3)
    target = transform_points(vertices * [1.05, 0.95, 1.0], pose)
    # The truth: the same transfer of the noise-free motion.
    truth = transfer_displacements(vertices, clean, target, method=method, faces=faces, smooth=False)
    raw = transfer_displacements(vertices, noisy, target, method=method, faces=faces, smooth=False)
    smoothed = transfer_displacements(vertices, noisy, target, method=method, faces=faces)
    rough = lambda d: np.percentile(displacement_roughness(d, faces), 95)
    assert rough(smoothed) < 0.5 * rough(raw)
    error = lambda d: np.linalg.norm(d - truth, axis=2).mean()
    assert error(smoothed) <= error(raw)
    # and fewer crumpled triangles on the moved target
    flips = lambda d: sum(mesh_quality(target + x, faces)["normal_jumps"] for x in d)
    assert flips(smoothed) <= flips(raw)


def test_smoothed_caricature_does_not_amplify_noise(fine_sphere, helpers):
    vertices, faces = fine_sphere
    mean = vertices
    person = vertices * 1.04 + helpers.bump(vertices, (0, 0, 80), 40.0, (0, 0, 6)) + _jitter(vertices, 7)
    for factor in (0.0, 0.5, 1.0):            # between the mean and the person: exact, smoothing or not
        assert np.allclose(exaggerate(person, mean, factor, faces=faces), mean + factor * (person - mean))
    raw = exaggerate(person, mean, 2.5, faces=faces, smooth=False)
    smoothed = exaggerate(person, mean, 2.5, faces=faces)
    # beyond the person, only the smooth part of the difference grows
    rough = lambda c: np.percentile(displacement_roughness(c - person, faces), 95)
    assert rough(smoothed) < 0.35 * rough(raw)
    truth = vertices * 1.06 + 2.5 * helpers.bump(vertices, (0, 0, 80), 40.0, (0, 0, 6))   # noise-free x2.5
    error = lambda c: np.linalg.norm(c - truth, axis=1).mean()
    assert error(smoothed) < error(raw)
    assert mesh_quality(smoothed, faces)["normal_jumps"] <= mesh_quality(raw, faces)["normal_jumps"]


def test_cli_no_smooth(sphere, helpers, tmp_path):
    from facereg.cli import app

    vertices, faces = sphere
    people = {f"s{i}": {"neutral": vertices * (1 + 0.03 * i) + _jitter(vertices, i, 0.8),
                        "joy": vertices * (1 + 0.03 * i) + _jitter(vertices, 20 + i, 0.8)
                        + helpers.bump(vertices, (0, -80, 0), 50.0, (0, 4, 9))} for i in range(2)}
    root = helpers.registered(tmp_path / "reg", faces, people)
    runner = CliRunner()
    outputs = {}
    for flag in ("--smooth", "--no-smooth"):
        out = tmp_path / f"t{flag}"
        result = runner.invoke(app, ["transfer", "--dataset", str(root), "--source-person", "s0",
                                     "--target-person", "s1", "-o", str(out), flag])
        assert result.exit_code == 0, result.output
        outputs[flag] = load_mesh(out / "joy.obj", unit="mm").vertices
        result = runner.invoke(app, ["caricature", "--dataset", str(root), "--person", "s1", "--factor", "2",
                                     "-o", str(tmp_path / f"c{flag}.obj"), flag])
        assert result.exit_code == 0, result.output
        outputs["c" + flag] = load_mesh(tmp_path / f"c{flag}.obj", unit="mm").vertices
    neutral = people["s1"]["neutral"]
    assert (np.percentile(displacement_roughness(outputs["--smooth"] - neutral, faces), 95)
            < np.percentile(displacement_roughness(outputs["--no-smooth"] - neutral, faces), 95))
    plain = caricature(root, "s1", factor=2.0, smooth=False).vertices
    assert np.abs(outputs["c--no-smooth"] - plain).max() < 1e-3
    assert np.abs(outputs["c--smooth"] - plain).max() > 0.1
