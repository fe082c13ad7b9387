"""The export-facing CLI: output extensions, `transfer --source A B`, posing an animated GLB in `render`."""

from __future__ import annotations

import os

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from facereg.cli import app
from facereg.export import read_glb_morphs, write_glb
from facereg.io import save_mesh
from facereg.mesh import FaceMesh

runner = CliRunner()


def _grid(k=12, size=100.0):
    """A face-sized (mm) bumpy grid facing +z: vertices (k*k, 3), faces."""
    u, v = np.meshgrid(np.linspace(-size / 2, size / 2, k), np.linspace(-size / 2, size / 2, k))
    z = 30.0 * np.exp(-(u ** 2 + v ** 2) / 2000.0)
    vertices = np.column_stack([u.ravel(), v.ravel(), z.ravel()])
    idx = np.arange(k * k).reshape(k, k)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = np.concatenate([np.column_stack([a, b, c]), np.column_stack([a, c, d])])
    return vertices, faces


@pytest.fixture
def people(tmp_path):
    """A source neutral, two source expressions and a target neutral in one topology (OBJ)."""
    vertices, faces = _grid()
    joy = vertices + np.column_stack([0.1 * vertices[:, 0], np.zeros(len(vertices)), np.zeros(len(vertices))])
    surprise = vertices + np.column_stack([np.zeros(len(vertices)), 0.1 * np.maximum(vertices[:, 1], 0),
                                           np.zeros(len(vertices))])
    folder = tmp_path / "in"
    folder.mkdir()
    paths = {}
    for name, points in (("A0", vertices), ("A_joy", joy), ("A_surprise", surprise), ("B0", 1.1 * vertices)):
        paths[name] = folder / f"{name}.obj"
        save_mesh(paths[name], FaceMesh(points, faces))
    return paths


def _one_error_line(result, text):
    assert result.exit_code == 2, result.output
    lines = result.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and text in lines[0], result.stderr


# ---- output extension must match the format -----------------------------------------------------------
@pytest.mark.parametrize("argv, text", [
    (["animate", "s00", "--dataset", "{d}", "-o", "{d}/t.obj"], "unsupported output '.obj'; use .glb"),
    (["animate", "s00", "--dataset", "{d}", "-o", "{d}/t.glb", "--obj-sequence", "{d}/frames.glb"],
     "--obj-sequence is a folder"),
    (["transfer", "--dataset", "{d}", "--source-person", "a", "--target-person", "b", "-o", "{d}/x.obj"],
     "unsupported output '.obj'; give OUT.glb or a folder"),
    (["caricature", "--dataset", "{d}", "--person", "a", "-o", "{d}/c.stl"], "unsupported output '.stl'"),
    (["mpeg4", "expression", "joy", "--face", "{d}/f.obj", "-o", "{d}/e.obj"], "unsupported output '.obj'"),
    (["mpeg4", "play", "{d}/x.fap", "--face", "{d}/f.obj", "-o", "{d}/p.png"], "unsupported output '.png'"),
    (["mpeg4", "visemes", "p a", "--face", "{d}/f.obj", "-o", "{d}/v"], "unsupported output '(no extension)'"),
    (["render", "{d}/m.obj", "-o", "{d}/r.glb"], "unsupported output '.glb'"),
])
def test_output_extension_that_does_not_match_the_format_exits_2(tmp_path, argv, text):
    folder = tmp_path / "work"
    folder.mkdir()
    result = runner.invoke(app, [word.format(d=folder) for word in argv])
    _one_error_line(result, text)
    assert os.listdir(folder) == []          # no file, no folder named like a file


# ---- transfer --source A B -------------------------------------------------------------------------------
@pytest.mark.parametrize("form", ["several after one flag", "repeated flag", "flag=value then more"])
def test_transfer_accepts_several_sources_after_one_flag(people, tmp_path, form):
    p = {k: str(v) for k, v in people.items()}
    sources = {"several after one flag": ["--source", p["A_joy"], p["A_surprise"]],
               "repeated flag": ["--source", p["A_joy"], "--source", p["A_surprise"]],
               "flag=value then more": [f"--source={p['A_joy']}", p["A_surprise"]]}[form]
    out = tmp_path / "out.glb"
    result = runner.invoke(app, ["transfer", "--source-neutral", p["A0"], *sources, "--target", p["B0"],
                                 "-o", str(out), "--frame", "scan"])
    assert result.exit_code == 0, result.output
    back = read_glb_morphs(out)
    assert back.target_names == ["A_joy", "A_surprise"]
    # plain transfer: B gets A's displacements (x stretch for joy, raised top for surprise)
    assert np.ptp(back.displacements[0][:, 0]) > 5 and np.abs(back.displacements[0][:, 1]).max() < 1
    assert back.displacements[1][:, 1].max() > 3


def test_transfer_words_after_other_options_stay_extra_arguments(people, tmp_path):
    p = {k: str(v) for k, v in people.items()}
    result = runner.invoke(app, ["transfer", "--source-neutral", p["A0"], "--source", p["A_joy"], "--target",
                                 p["B0"], p["A_surprise"], "-o", str(tmp_path / "out.glb")])
    _one_error_line(result, "unexpected extra argument")
    assert not (tmp_path / "out.glb").exists()


# ---- render an animated GLB at a chosen pose ----------------------------------------------------------------
@pytest.fixture
def animated_glb(tmp_path):
    vertices, faces = _grid(k=16)
    n = len(vertices)
    open_ = np.column_stack([np.zeros(n), -0.3 * np.maximum(-vertices[:, 1], 0), np.zeros(n)])
    turn = np.column_stack([np.zeros(n), np.zeros(n), -0.4 * vertices[:, 0]])
    path = tmp_path / "anim.glb"
    write_glb(path, vertices=vertices, faces=faces, morph_targets={"open": open_, "turn": turn},
              animation=([0.0, 1.0, 2.0], [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    return path


def _render(glb, out, *options):
    result = runner.invoke(app, ["render", str(glb), "-o", str(out), "--size", "64", "--antialias", "1",
                                 "--yaw", "30", *options])
    assert result.exit_code == 0, result.output
    from facereg.io.image import read_image

    return read_image(out).astype(int)


def test_render_poses_an_animated_glb_by_time_frame_or_weights(animated_glb, tmp_path):
    rest = _render(animated_glb, tmp_path / "rest.png")
    by_frame = _render(animated_glb, tmp_path / "f1.png", "--frame", "1")
    by_time = _render(animated_glb, tmp_path / "t1.png", "--time", "1")
    by_weights = _render(animated_glb, tmp_path / "w1.png", "--weights", "open=1")
    by_values = _render(animated_glb, tmp_path / "v1.png", "--weights", "1,0")
    assert np.abs(by_frame - rest).mean() > 1.0           # the pose shows, not the rest pose
    assert np.array_equal(by_frame, by_time) and np.array_equal(by_frame, by_weights)
    assert np.array_equal(by_frame, by_values)
    # between keyframes: glTF's LINEAR interpolation of the weights
    assert np.array_equal(_render(animated_glb, tmp_path / "t15.png", "--time", "1.5"),
                          _render(animated_glb, tmp_path / "w15.png", "--weights", "turn=0.5,open=0.5"))
    assert np.abs(_render(animated_glb, tmp_path / "f2.png", "--frame", "2") - by_frame).mean() > 1.0


@pytest.mark.parametrize("options, text", [
    (["--frame", "3"], "--frame 3: the animation has 3 keyframes (0 to 2)"),
    (["--time", "2.5"], "--time 2.5: the animation lasts 2 s"),
    (["--time", "1", "--frame", "1"], "give one of --time / --frame, not several"),
    (["--weights", "smile=1"], "--weights: no morph target 'smile'; the file has open, turn"),
    (["--weights", "1"], "--weights has 1 values for 2 morph targets (open, turn)"),
    (["--weights", "open=x"], "bad --weights value 'open=x'"),
])
def test_render_pose_mistakes_are_one_line(animated_glb, tmp_path, options, text):
    out = tmp_path / "out"
    out.mkdir()
    result = runner.invoke(app, ["render", str(animated_glb), "-o", str(out / "r.png"), "--size", "32", *options])
    _one_error_line(result, text)
    assert os.listdir(out) == []


def test_render_pose_needs_morph_targets(people, tmp_path):
    result = runner.invoke(app, ["render", str(people["A0"]), "-o", str(tmp_path / "r.png"), "--frame", "0"])
    _one_error_line(result, "--frame poses the morph targets of an animated .glb; this input has none")


# ---- every GLB the mpeg4 writers produce is validator-clean ------------------------------------------------
@pytest.mark.parametrize("argv", [["mpeg4", "expression", "surprise", "--duration", "0.4"],
                                  ["mpeg4", "play", "{fap}/vreng/fear.fap"],
                                  ["mpeg4", "visemes", "p A: m"]])
def test_mpeg4_glbs_of_james_pass_the_khronos_validator(menpo_dir, fap_dir, tmp_path, argv):
    from test_gltf import validate

    out = tmp_path / "out.glb"
    result = runner.invoke(app, [word.format(fap=fap_dir) for word in argv] + [
        "--face", str(menpo_dir / "james.obj"), "--landmarks", str(menpo_dir / "james.ljson"), "-o", str(out)])
    assert result.exit_code == 0, result.output
    report = validate(out)
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]
    back = read_glb_morphs(out)
    assert all(name.startswith("FAP_") for name in back.target_names)
    assert np.abs(back.weights).max() <= 1.0 + 1e-6


def test_mpeg4_glbs_of_a_registered_scan_with_holes_pass_the_khronos_validator(menpo_dir, fap_dir, tmp_path):
    # issue 15: on a registered scan with holes `mpeg4 play` wrote zero-length NORMALs at degenerate
    # triangles (ACCESSOR_VECTOR3_NON_UNIT); holes over a cheek, the brow and under the nose
    from test_gltf import validate

    from facereg.io import load_mesh
    from facereg.io.landmarks import read_landmarks
    from facereg.registration.dataset import save_registration
    from facereg.registration.subdivide import register

    scan = load_mesh(menpo_dir / "james.obj")
    landmarks = read_landmarks(menpo_dir / "james.ljson")
    ibug = landmarks.positions
    centres = np.stack([0.5 * (ibug[2] + ibug[31]), ibug[19] + 0.3 * (ibug[19] - ibug[37]), ibug[33]])
    centroids = scan.vertices[scan.faces].mean(axis=1)
    near = np.linalg.norm(centroids[:, None] - centres[None], axis=2).min(axis=1) < 7.0
    assert near.sum() > 20
    holed = FaceMesh(scan.vertices, scan.faces[~near], uv=scan.uv,
                     face_uv=None if scan.face_uv is None else scan.face_uv[~near], texture=scan.texture)
    registration = register(holed, landmarks, levels=3)
    counts = registration.status_counts()
    assert counts["fallback"] + counts["outside"] > 0  # some vertices fell into the holes
    save_registration(tmp_path / "holed.obj", registration, holed)
    for argv in (["mpeg4", "play", str(fap_dir / "vreng" / "surp.fap")], ["mpeg4", "expression", "joy", "--duration", "0.4"]):
        out = tmp_path / f"{argv[1]}.glb"
        result = runner.invoke(app, argv + ["--face", str(tmp_path / "holed.obj"), "-o", str(out)])
        assert result.exit_code == 0, result.output
        report = validate(out)
        assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]
