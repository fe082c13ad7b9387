"""Playing FAP streams, expressions and visemes to GLB, and fitting FAPs to an expression."""

from __future__ import annotations

import numpy as np
import pytest

from facereg.errors import FaceRegError
from facereg.export.gltf import read_glb_morphs
from facereg.io.fap import read_fap
from facereg.export.gltf import write_glb
from facereg.mpeg4.animate import (expression, fit_faps, fit_stream, mpeg4_expression, mpeg4_play,
                                   mpeg4_visemes, play, play_values)


@pytest.fixture(scope="module")
def ict(ict_archive):
    from facereg.mpeg4.face import ict_face

    return ict_face()


def _mpeg(face, vertices):
    return face.to_mpeg4_points(vertices)


def _write(path, animation):
    """What the CLI does with an animation (the writer lives above the mpeg4 layer)."""
    write_glb(path, vertices=animation.vertices, faces=animation.faces, morph_targets=animation.targets,
              animation=(animation.times_s, animation.weights), name=animation.name, **animation.texture)
    return path


def test_a_sample_fap_file_plays_to_glb_with_the_same_frames(ict, fap_dir, tmp_path):
    path = fap_dir / "vreng" / "sad.fap"
    result = mpeg4_play(path, face=ict)
    stream = read_fap(path)
    assert result.frame_count == stream.frame_count and len(result.targets) > 0
    frames = play(stream, ict)
    assert np.allclose(result.frames(), frames)
    glb = read_glb_morphs(_write(tmp_path / "sad.glb", result))
    assert glb.weights.shape == (stream.frame_count, len(result.targets))
    assert np.allclose(glb.times_s, np.arange(stream.frame_count) / stream.frame_rate, atol=1e-5)
    # the GLB's neutral + weights @ targets reproduces the played frames (float32 precision)
    k = int(np.argmax(np.abs(glb.weights).sum(axis=1)))
    from_glb = glb.vertices + np.tensordot(glb.weights[k], glb.displacements, axes=1)
    assert len(from_glb) >= ict.vertex_count
    moved = np.abs(frames[k] - ict.vertices).max()
    assert moved > 1.0
    assert abs(np.abs(from_glb - glb.vertices).max() - moved) < 0.05


def test_greta_and_xface_quirk_files_play(ict, fap_dir, tmp_path):
    for path in (fap_dir / "greta" / "AU_Interpolation_1131.fap", fap_dir / "greta" / "1-Welcome_1.fap"):
        result = mpeg4_play(path, face=ict)
        assert result.frame_count == 2      # one pose, held for one frame
        assert _write(tmp_path / f"{path.stem}.glb", result).stat().st_size > 1000


def test_eyeball_faps_are_reported_unsupported(ict, fap_dir, tmp_path):
    result = mpeg4_play(fap_dir / "vreng" / "eyes.fap", face=ict)
    assert set(result.unsupported) == {23, 24, 25, 26}


def test_joy_raises_and_stretches_the_lip_corners(ict):
    joy = _mpeg(ict, expression(ict, "joy"))
    neutral = _mpeg(ict, ict.vertices)
    left, right = ict.fp_vertex["8.3"], ict.fp_vertex["8.4"]
    assert joy[left, 1] > neutral[left, 1] + 3 and joy[right, 1] > neutral[right, 1] + 3
    assert joy[left, 0] > neutral[left, 0] + 3 and joy[right, 0] < neutral[right, 0] - 3


def test_surprise_raises_the_brows_and_opens_the_jaw(ict):
    surprise = _mpeg(ict, expression(ict, "surprise"))
    neutral = _mpeg(ict, ict.vertices)
    for fp in ("4.1", "4.3", "4.5"):
        assert surprise[ict.fp_vertex[fp], 1] > neutral[ict.fp_vertex[fp], 1] + 5
    chin = ict.fp_vertex["2.1"]
    assert surprise[chin, 1] < neutral[chin, 1] - 3


def test_expression_and_visemes_write_glb(ict, tmp_path):
    result = mpeg4_expression(ict, "anger", duration_s=0.4)
    glb = read_glb_morphs(_write(tmp_path / "anger.glb", result))
    assert glb.weights.shape == (10, len(result.targets)) and np.abs(glb.weights).max() > 0
    visemes = mpeg4_visemes("p A: m", face=ict)
    assert visemes.frame_count >= 9
    mouth = visemes.frames()[:, ict.fp_vertex["8.2"]] @ ict.rotation[1]
    assert mouth.min() < mouth[0] - 5      # "A:" drops the lower lip
    _write(tmp_path / "pam.glb", visemes)
    with pytest.raises(FaceRegError, match="unknown expression"):
        mpeg4_expression(ict, "glee")


def test_fit_recovers_known_fap_values(ict):
    truth = np.zeros(68)
    truth[[3 - 1, 19 - 1, 33 - 1, 53 - 1, 59 - 1, 52 - 1]] = [250, 300, 200, 120, 150, -200]
    target = play_values(ict, truth[None])[0]
    fit = fit_faps(target, ict, align=False)
    assert fit.rms_mm < 0.3 and fit.baseline_rms_mm > 1.0    # open_jaw is linearised in the fit
    for n in (19, 33, 53, 59, 52):
        assert fit.values[n - 1] == pytest.approx(truth[n - 1], abs=15), n
    stream = fit_stream(fit)
    assert stream.mask[0, 19 - 1] and not stream.mask[0, 0]


def test_fit_of_an_ict_smile_beats_the_no_motion_baseline(ict_archive):
    from facereg.mpeg4.face import ict_face

    neutral = ict_face()
    smile = ict_face(expression_weights={"mouthSmile_L": 1.0, "mouthSmile_R": 1.0})
    # the same vertices in a rigidly moved frame: the fit aligns first
    rotation = np.array([[0.96, 0.0, 0.28], [0.0, 1.0, 0.0], [-0.28, 0.0, 0.96]])
    moved = smile.vertices @ rotation.T + [3.0, -4.0, 10.0]
    fit = fit_faps(moved, neutral)
    assert fit.rms_mm < 0.8 * fit.baseline_rms_mm    # local FAPs cannot show all of a smile
    assert fit.values[59 - 1] > 50 and fit.values[60 - 1] > 50      # lip corners up


def test_a_registered_obj_with_its_sidecar_plays_with_topology_regions(menpo_dir, fap_dir, tmp_path):
    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks
    from facereg.mpeg4.face import load_face
    from facereg.registration.dataset import save_registration
    from facereg.registration.subdivide import register

    scan = load_mesh(menpo_dir / "james.obj")
    registration = register(scan, read_landmarks(menpo_dir / "james.ljson"), levels=2)
    save_registration(tmp_path / "james_reg.obj", registration, scan)
    face = load_face(tmp_path / "james_reg.obj")       # no landmark file: the first 68 base points
    assert face.registered and face.vertex_count == registration.vertex_count
    assert np.array_equal(face.face_label, registration.topology.face_parent)
    assert np.allclose(face.landmarks, registration.vertices[:68], atol=1e-4)
    values = np.zeros(68)
    values[3 - 1] = 300
    chin = face.fp_vertex["2.1"]
    drop = (face.vertices[chin] - play_values(face, values[None])[0][chin]) @ face.rotation[1]
    assert drop == pytest.approx(300 * face.fapu.MNS, rel=0.01)
    result = mpeg4_play(fap_dir / "vreng" / "joy.fap", face=tmp_path / "james_reg.obj")
    assert result.frame_count == 20 and result.texture.get("texture") is not None


def test_fit_error_table_on_ict_instances(ict_archive):
    from facereg.mpeg4.evaluate import evaluate_mpeg4, format_table

    result = evaluate_mpeg4(None, subjects=1, expressions=("joy", "surprise"))
    assert [row["expression"] for row in result["rows"]] == ["joy", "surprise"]
    for row in result["rows"]:
        assert row["fit"]["rms_mm"] < row["baseline"]["rms_mm"]
    assert "surprise" in format_table(result)


def surprise_values(duration_s):
    from facereg.mpeg4.animate import expression_track
    from facereg.mpeg4.deform import effective_faps

    return effective_faps(expression_track("surprise", duration_s=duration_s))


def test_exported_targets_are_named_and_normalised(ict, fap_dir, tmp_path):
    import re

    import pygltflib

    from facereg.export.animation import write_mpeg4_animation
    from facereg.mpeg4.animate import stream_values

    stream = read_fap(fap_dir / "vreng" / "fear.fap")
    result = mpeg4_play(fap_dir / "vreng" / "fear.fap", face=ict)
    names = list(result.targets)
    assert all(re.fullmatch(r"FAP_\d\d_[a-z_]+(_-?\d+_to_-?\d+)?", name) for name in names), names
    assert np.abs(result.weights).max() <= 1.0 + 1e-9
    linear = [k for k, name in enumerate(names) if "_to_" not in name and not name.startswith("FAP_03")]
    # each linear target is the animation's peak of its FAP: |weight| reaches exactly 1
    assert np.allclose(np.abs(result.weights[:, linear]).max(axis=0), 1.0)
    path = write_mpeg4_animation(tmp_path / "fear.glb", result)
    glb = read_glb_morphs(path)
    assert glb.target_names == names
    amplitudes = pygltflib.GLTF2().load(str(path)).meshes[0].extras["targetAmplitudes"]
    # weights turn back into the stream's FAP values through the documented amplitudes
    values = stream_values(stream)
    for k in linear:
        a = amplitudes[names[k]]
        fap_values = a["from"] + glb.weights[:, k] * (a["to"] - a["from"])
        assert np.allclose(fap_values, values[:, a["fap"] - 1], atol=1e-3 * abs(a["to"]))
    # the normalised targets play the same frames as the FAP basis
    assert np.allclose(result.frames(), play(stream, ict), atol=1e-6)
    # rotation intervals: weights in [0, 1], one readable name per interval
    surprise = mpeg4_expression(ict, "surprise", duration_s=0.4)
    jaw = [k for k, name in enumerate(surprise.targets) if name.startswith("FAP_03_open_jaw")]
    assert jaw and all(re.fullmatch(r"FAP_03_open_jaw(_\d+_to_\d+)?", list(surprise.targets)[k]) for k in jaw)
    assert surprise.weights[:, jaw].min() >= 0 and surprise.weights[:, jaw].max() <= 1
    # every target is reached: weight 1 is a pose the animation shows, not a 1080-MNS jaw drop
    assert np.allclose(np.abs(surprise.weights).max(axis=0), 1.0)
    assert np.allclose(np.abs(result.weights).max(axis=0), 1.0)
    assert np.allclose(surprise.frames(), play_values(ict, surprise_values(0.4)), atol=1e-6)
