"""ARKit takes: Live Link Face CSV and JSON frames, resampling, driving a rig GLB, bad input.

No shared data: the rig is a small textured grid with ARKit-named morph targets.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from facereg.animation.arkit import ARKIT_NAMES, parse_live_link_csv, read_take, resample_take
from facereg.cli import app
from facereg.errors import InputFileError
from facereg.export import read_glb_morphs, write_glb
from tests.export.test_gltf import http_root  # noqa: F401  (fixture)
from tests.helpers import grid_mesh

# A hand-written Live Link Face take: 4 frames at 60 fps (frame field 00..03), three of the 52 shape
# columns in Apple's capitalised spelling, and the head rotation columns (radians).
LIVE_LINK_CSV = """Timecode,BlendShapeCount,EyeBlinkLeft,JawOpen,TongueOut,HeadYaw,HeadPitch,HeadRoll
10:51:07:00.000,52,0.0,0.10,0.5,0.0,0.0,0.0
10:51:07:01.000,52,0.5,0.20,0.5,0.1,0.0,0.0
10:51:07:02.000,52,1.0,0.30,0.5,0.2,0.0,0.0
10:51:07:03.000,52,0.5,0.40,0.5,0.3,0.0,0.0
"""


def test_live_link_csv_columns_times_and_rotations():
    take = parse_live_link_csv(LIVE_LINK_CSV, fps=60)
    assert take.names == ("eyeBlinkLeft", "jawOpen", "tongueOut")      # ARKit spelling, Apple's order
    np.testing.assert_allclose(take.times_s, [0, 1 / 60, 2 / 60, 3 / 60])
    np.testing.assert_allclose(take.weights[:, 0], [0.0, 0.5, 1.0, 0.5])
    np.testing.assert_allclose(take.rotations["HeadYaw"], [0.0, 0.1, 0.2, 0.3])
    assert set(take.rotations) == {"HeadYaw", "HeadPitch", "HeadRoll"}


def test_timecode_rate_is_guessed_from_the_frame_numbers():
    rows = ["Timecode,BlendShapeCount,JawOpen"] + [f"00:00:{f // 60:02d}:{f % 60:02d}.000,52,{f / 119:.4f}"
                                                   for f in range(120)]
    take = parse_live_link_csv("\n".join(rows))
    assert take.duration_s == pytest.approx(119 / 60)                 # frames count to 59: 60 fps


def test_resampling_is_linear_between_frames():
    take = resample_take(parse_live_link_csv(LIVE_LINK_CSV, fps=60), 120)
    assert take.frame_count == 7
    np.testing.assert_allclose(take.weights[:, take.names.index("jawOpen")],
                               [0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40])
    np.testing.assert_allclose(take.rotations["HeadYaw"][1], 0.05)


def test_json_frames_either_spelling(tmp_path):
    path = tmp_path / "take.json"
    path.write_text(json.dumps([{"t": 0.0, "weights": {"jawOpen": 0.0, "eyeBlink_L": 1.0}},
                                {"t": 0.5, "weights": {"JawOpen": 1.0}, "head": [0.1, 0.0, 0.0]}]))
    take = read_take(path)
    assert take.names == ("eyeBlinkLeft", "jawOpen")
    np.testing.assert_allclose(take.weights, [[1.0, 0.0], [0.0, 1.0]])
    # a rig with ICT's names reads the same weights
    np.testing.assert_allclose(take.weights_for(["jawOpen", "eyeBlink_L", "browDown_L"]),
                               [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    # ICT's halves of a split ARKit shape both take its weight
    split = read_take(path).weights_for(["browInnerUp_L", "browInnerUp_R"])
    assert split.shape == (2, 2)
    path.write_text(json.dumps([{"t": 0.0, "weights": {"browInnerUp": 0.7}}]))
    np.testing.assert_allclose(read_take(path).weights_for(["browInnerUp_L", "browInnerUp_R", "cheekPuff"]),
                               [[0.7, 0.7, 0.0]])


@pytest.mark.parametrize("text, message", [
    ("", "empty file; expected a Live Link Face CSV"),
    ("Frame,JawOpen\n0,0.1\n", "no Timecode column in the first row"),
    ("Timecode,BlendShapeCount,Foo\n00:00:00:00.000,52,1\n", "no ARKit blendshape column"),
    ("Timecode,BlendShapeCount,JawOpen\n", "the take has a header but no frames"),
    ("Timecode,BlendShapeCount,JawOpen\n00:00:00:00.000,52\n", "row 2 has 2 values for 3 columns"),
    ("Timecode,BlendShapeCount,JawOpen\n00:00:00:00.000,52,wide\n", "a blendshape value is not a number"),
    ("Timecode,BlendShapeCount,JawOpen\nnoon,52,0.1\n", "row 2: timecode 'noon' is neither"),
])
def test_bad_csv_is_one_line_error(text, message, tmp_path):
    path = tmp_path / "take.csv"
    path.write_text(text)
    with pytest.raises(InputFileError, match=message) as caught:
        read_take(path)
    assert "\n" not in str(caught.value) and str(caught.value).startswith(str(path))


@pytest.fixture()
def rig_glb(tmp_path):
    """A textured grid with two ARKit-named morph targets (and no tongueOut)."""
    mesh = grid_mesh(12, 120.0)
    n = mesh.vertex_count
    blink = np.zeros((n, 3))
    blink[:, 1] = -2.0 * (mesh.vertices[:, 0] > 0)
    jaw = np.zeros((n, 3))
    jaw[:, 1] = -10.0 * (mesh.vertices[:, 1] < 0)
    path = tmp_path / "rig.glb"
    write_glb(path, vertices=mesh.vertices, faces=mesh.faces, uv=mesh.uv, face_uv=mesh.face_uv, texture=mesh.texture,
              morph_targets={"eyeBlinkLeft": blink, "jawOpen": jaw})
    take = tmp_path / "take.csv"
    take.write_text(LIVE_LINK_CSV)
    return path, take


def test_drive_writes_the_take_as_the_glb_animation(rig_glb, tmp_path):
    rig, take = rig_glb
    out = tmp_path / "driven.glb"
    result = CliRunner().invoke(app, ["drive", str(rig), "--arkit", str(take), "-o", str(out), "--fps", "120",
                                      "--take-fps", "60"])
    assert result.exit_code == 0, result.output
    assert "7 frames at 120 fps, 2 of 2 shapes driven, head rotation" in result.stderr
    assert "note: the rig has no tongueOut" in result.stderr
    glb = read_glb_morphs(out)
    assert glb.target_names == ["eyeBlinkLeft", "jawOpen"]
    np.testing.assert_allclose(glb.times_s, np.arange(7) / 120, atol=1e-6)
    np.testing.assert_allclose(glb.weights[:, 1], [0.10, 0.15, 0.20, 0.25, 0.30, 0.35, 0.40], atol=1e-6)
    from tests.export.test_gltf import validate

    report = validate(out)
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]
    assert report["info"]["animationCount"] == 1


def test_drive_renders_a_video(rig_glb, tmp_path):
    rig, take = rig_glb
    out = tmp_path / "driven.mp4"
    result = CliRunner().invoke(app, ["drive", str(rig), "--arkit", str(take), "-o", str(out), "--fps", "30",
                                      "--size", "64", "--no-head"])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 1000 and "head rotation" not in result.stderr


def test_driven_frames_rotate_the_head():
    from facereg.export.drive import head_rotations

    rotation = head_rotations(np.array([np.pi / 2]), np.array([0.0]), np.array([0.0]))[0]
    np.testing.assert_allclose(rotation @ [0, 0, 1], [1, 0, 0], atol=1e-12)   # yaw about +y


@pytest.mark.parametrize("arguments, message", [
    (["drive", "{rig}", "--arkit", "{missing}", "-o", "{out}.glb"], "file not found"),
    (["drive", "{rig}", "--arkit", "{take}", "-o", "{out}.obj"], "unsupported output '.obj'"),
    (["drive", "{obj}", "--arkit", "{take}", "-o", "{out}.glb"], "unsupported rig '.obj'"),
    (["drive", "{rig}", "--arkit", "{bad}", "-o", "{out}.glb"], "no ARKit blendshape column"),
    (["drive", "{rig}", "--arkit", "{take}", "-o", "{out}.glb", "--fps", "0"], "--fps"),
])
def test_drive_bad_input_is_one_line_exit_2(arguments, message, rig_glb, tmp_path):
    rig, take = rig_glb
    bad = tmp_path / "bad.csv"
    bad.write_text("Timecode,Foo\n00:00:00:00.000,1\n")
    obj = tmp_path / "rig.obj"
    obj.write_text("v 0 0 0\n")
    values = dict(rig=rig, take=take, missing=tmp_path / "missing.csv", out=tmp_path / "out", obj=obj, bad=bad)
    result = CliRunner().invoke(app, [a.format(**values) for a in arguments])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines


def test_arkit_names_match_live_link_columns():
    # Live Link Face's CSV header spells the 52 names capitalised, in the same order
    header = ",".join(n[0].upper() + n[1:] for n in ARKIT_NAMES)
    take = parse_live_link_csv(f"Timecode,BlendShapeCount,{header}\n00:00:00:00.000,52,{','.join(['0.5'] * 52)}\n")
    assert take.names == ARKIT_NAMES


@pytest.mark.browser
def test_threejs_plays_a_driven_rig_with_head_rotation(rig_glb, http_root):
    from tests.export.test_gltf import CHROMIUM, _node

    rig, take = rig_glb
    base_url, folder = http_root
    result = CliRunner().invoke(app, ["drive", str(rig), "--arkit", str(take), "-o", str(folder / "driven.glb"),
                                      "--fps", "30", "--take-fps", "4"])
    assert result.exit_code == 0, result.output
    url = f"{base_url}/harness/morph_page.html?glb=/data/driven.glb&seconds=1.2"
    played = _node("run_three.cjs", url, str(CHROMIUM))[0]
    assert played["ok"], played["errors"] + played["console"]
    assert played["morphTargetNames"] == ["eyeBlinkLeft", "jawOpen"] and played["animationCount"] == 1
    weights = np.array([s["weights"] for s in played["samples"]])
    assert np.ptp(weights[:, 0]) > 0.2 and np.ptp(weights[:, 1]) > 0.05, "the morph targets must move"
