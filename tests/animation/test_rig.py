"""The ARKit rig: names, sidedness, lid gap, truth on an ICT-built person, cache, topology checks.

The target is an ICT identity in a random pose, registered like a scan with its own landmarks: its
true expression shapes are ICT's deltas at the same surface points (ICT's expressions add to any
identity unchanged), rotated by the pose.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facereg.animation.arkit import ARKIT_FROM_ICT, ARKIT_NAMES
from facereg.errors import DatasetError

pytestmark = pytest.mark.shared_data

SIDED = [n for n in ARKIT_NAMES if n.endswith(("Left", "Right"))
         and n not in ("jawLeft", "jawRight", "mouthLeft", "mouthRight")]


@pytest.fixture(scope="module")
def model(ict_archive):
    from facereg.models.ict import load_ict

    return load_ict(ict_archive)


@pytest.fixture(scope="module")
def shapes(ict_archive):
    from facereg.animation.rig import ict_shapes

    return ict_shapes(source=ict_archive)


@pytest.fixture(scope="module")
def person(model):
    """An ICT identity posed like a scan, registered with its own landmarks; its exact shapes."""
    from facereg.animation.rig import ict_registration

    rng = np.random.default_rng(17)
    identity = model.random_identity_weights(rng, count=30)
    rotation = Rotation.from_euler("yxz", [18, -8, 5], degrees=True).as_matrix()
    shift = np.array([12.0, -30.0, -600.0])
    posed = model.instance(identity) @ rotation.T + shift
    registration, triangle = ict_registration(model, vertices=posed)
    corners = model.faces[triangle]

    def truth(ict_names):
        rows = [model.expression_index(n) for n in ict_names]
        delta = np.asarray(model.expression_deltas[rows], dtype=np.float64).sum(axis=0)
        return np.einsum("nk,nkd->nd", registration.scan_barycentric, delta[corners]) @ rotation.T

    return dict(registration=registration, rotation=rotation, truth=truth)


@pytest.fixture(scope="module")
def rigs(person, shapes):
    from facereg.animation.rig import build_rig

    reg = person["registration"]
    return {names: build_rig(reg.vertices, reg.faces, names=names, status=reg.status, shapes=shapes)
            for names in ("arkit", "ict")}


def test_arkit_names_are_apples_52_and_cover_ict(model):
    assert len(ARKIT_NAMES) == len(set(ARKIT_NAMES)) == 52
    assert ARKIT_NAMES[:2] == ("eyeBlinkLeft", "eyeLookDownLeft") and ARKIT_NAMES[17] == "jawOpen"
    used = [p for parts in ARKIT_FROM_ICT.values() for p in parts]
    assert sorted(used) == sorted(model.config_expression_names)     # each of ICT's 53 exactly once
    assert ARKIT_FROM_ICT["browInnerUp"] == ("browInnerUp_L", "browInnerUp_R")
    assert ARKIT_FROM_ICT["eyeBlinkLeft"] == ("eyeBlink_L",) and ARKIT_FROM_ICT["jawLeft"] == ("jawLeft",)
    assert ARKIT_FROM_ICT["tongueOut"] == ()


def test_rig_names_arkit_and_ict(rigs, model):
    assert rigs["arkit"].names == [n for n in ARKIT_NAMES if n != "tongueOut"]
    assert any("tongueOut absent" in note for note in rigs["arkit"].notes)
    assert rigs["ict"].names == list(model.config_expression_names)
    assert rigs["ict"].notes == []


def test_split_shapes_are_the_sum_of_their_halves(rigs):
    arkit, ict = rigs["arkit"], rigs["ict"]
    for name in ("browInnerUp", "cheekPuff"):
        halves = ict.displacement(f"{name}_L") + ict.displacement(f"{name}_R")
        # equal up to the non-linearity of the triangle frames' normal (the puffed cheek bends) and
        # the fade where a half moves less than 0.1 mm (locality_mm): within 5 % of motions of 5+ mm
        assert np.abs(halves).max() > 5.0
        np.testing.assert_allclose(arkit.displacement(name), halves, atol=0.05 * np.abs(halves).max())
    np.testing.assert_allclose(arkit.displacement("jawOpen"), ict.displacement("jawOpen"), atol=1e-9)


def test_left_and_right_shapes_stay_on_their_side(rigs, person, shapes):
    rig, rotation = rigs["arkit"], person["rotation"]
    left_axis = rotation @ np.array([1.0, 0.0, 0.0])          # ICT +x = the subject's left
    midline = rig.neutral[[27, 28, 29, 30, 33, 51, 57, 8]].mean(axis=0)   # iBUG midline base points
    side = (rig.neutral - midline) @ left_axis
    ict_side = shapes.neutral[:, 0]
    for name in SIDED:
        own = 1.0 if name.endswith("Left") else -1.0
        motion = np.linalg.norm(rig.displacement(name), axis=1)
        ratio = motion[own * side > 15].sum() / max(motion[own * side < -15].sum(), 1e-9)
        source = np.linalg.norm(shapes.displacement(ARKIT_FROM_ICT[name][0]), axis=1)
        ict_ratio = source[own * ict_side > 15].sum() / max(source[own * ict_side < -15].sum(), 1e-9)
        # at least half of ICT's own sidedness, or the other side moving under 1 % of this side's
        # (ICT's ratios reach ~1000: half of that is sub-per-mille motion, already on its side)
        assert ratio > 5 and ratio > min(0.5 * ict_ratio, 100.0), (name, ratio, ict_ratio)


def test_blink_closes_this_faces_lids_as_ict_does(rigs, shapes):
    from facereg.animation.rig import lid_gaps

    rig = rigs["arkit"]
    rest, ict_rest = lid_gaps(rig.neutral, "ibug68"), lid_gaps(shapes.neutral, "ibug68")
    for name, side, other in (("eyeBlinkLeft", "left", "right"), ("eyeBlinkRight", "right", "left")):
        gap = lid_gaps(rig.neutral + rig.displacement(name), "ibug68")
        ict_gap = lid_gaps(shapes.neutral + shapes.displacement(ARKIT_FROM_ICT[name][0]), "ibug68")
        assert gap[side] / rest[side] < 0.2                        # closed: ICT leaves ~13 % of the gap
        assert abs(gap[side] / rest[side] - ict_gap[side] / ict_rest[side]) < 0.02


def test_blink_moves_the_lower_lid_as_the_true_shape_does(rigs, person):
    from facereg.animation.rig import lid_contours

    rig, contours = rigs["arkit"], lid_contours("ibug68", 4)
    relative = []
    for name, side in (("eyeBlinkLeft", "left"), ("eyeBlinkRight", "right")):
        lower = contours[side][1]
        truth = person["truth"](ARKIT_FROM_ICT[name])[lower]
        error = np.linalg.norm(rig.displacement(name)[lower] - truth, axis=1).mean()
        relative.append(error / np.linalg.norm(truth, axis=1).mean())
    # with the eye openings' triangles at full weight in the solve, ICT's squashed opening dragged
    # this face's lower lid (1.0 of its true motion on average); 0.57 with them light
    assert np.mean(relative) < 0.75, relative


def test_one_sided_blink_leaves_the_other_eye_open(rigs):
    from facereg.animation.rig import lid_gaps

    rig = rigs["arkit"]
    rest = lid_gaps(rig.neutral, "ibug68")
    for name, other in (("eyeBlinkLeft", "right"), ("eyeBlinkRight", "left")):
        gap = lid_gaps(rig.neutral + rig.displacement(name), "ibug68")
        # ICT's own one-sided blinks change the other eye's gap by under 0.001 %
        assert abs(gap[other] / rest[other] - 1.0) < 0.005, (name, gap[other] / rest[other])


def test_one_sided_lid_shapes_leave_the_other_eye_opening_still(shapes):
    from facereg.animation.rig import eye_opening_vertices

    for side, other in (("R", "left"), ("L", "right")):
        opening = eye_opening_vertices("ibug68", 4, side=other)
        for name in (f"eyeBlink_{side}", f"eyeSquint_{side}", f"eyeWide_{side}"):
            # ICT moves the other lids by under 0.01 mm; the opening is filled from them
            assert np.linalg.norm(shapes.displacement(name)[opening], axis=1).max() < 0.05, name


def test_shapes_match_the_true_shapes_of_an_ict_person(rigs, person):
    from facereg.animation.rig import eye_opening_vertices

    rig = rigs["arkit"]
    compared = ~eye_opening_vertices("ibug68", 4)   # the eye opening is a membrane on the rig, eyeball in truth
    errors, still = {}, {}
    for name in ("jawOpen", "mouthSmileLeft", "eyeBlinkRight", "browInnerUp", "mouthPucker", "noseSneerLeft"):
        truth = person["truth"](ARKIT_FROM_ICT[name])
        region = compared & (np.linalg.norm(truth, axis=1) > 0.3)
        errors[name] = np.linalg.norm(rig.displacement(name) - truth, axis=1)[region].mean()
        still[name] = np.linalg.norm(truth, axis=1)[region].mean()
        assert errors[name] < 0.35 * still[name], (name, errors[name], still[name])
    assert np.mean(list(errors.values())) < 1.0, errors


def test_ict_shapes_cache_is_written_once_and_read_back(tmp_path, ict_archive, shapes):
    from facereg.animation.rig import ict_shapes

    first = ict_shapes(source=ict_archive, cache_root=tmp_path)
    files = list((tmp_path / "rig").glob("*.npz"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    again = ict_shapes(source=ict_archive, cache_root=tmp_path)
    assert files[0].stat().st_mtime_ns == stamp
    np.testing.assert_array_equal(again.displacements, first.displacements)
    np.testing.assert_allclose(first.displacements, shapes.displacements)


def test_a_mesh_not_registered_is_refused():
    from facereg.animation.rig import match_topology

    with pytest.raises(DatasetError, match="in no shipped registered topology; give a neutral registered"):
        match_topology(np.array([[0, 1, 2], [1, 2, 3]]))


def test_rig_folder_has_one_obj_per_shape_and_one_texture(tmp_path, rigs):
    from facereg.animation.rig import Rig, write_rig_objs
    from facereg.io import load_mesh

    rig = rigs["arkit"]
    texture = np.full((8, 8, 3), 200, np.uint8)
    uv = np.zeros((len(rig.neutral), 2))
    textured = Rig(rig.neutral, rig.faces, rig.names[:2], rig.displacements[:2], uv=uv, face_uv=rig.faces,
                   texture=texture)
    write_rig_objs(tmp_path / "out", textured)
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names.count("neutral.png") == 1 and sum(n.endswith(".png") for n in names) == 1
    assert {"eyeBlinkLeft.obj", "eyeLookDownLeft.obj", "neutral.obj", "rig.json"} <= set(names)
    blink = load_mesh(tmp_path / "out" / "eyeBlinkLeft.obj", unit="mm")
    np.testing.assert_allclose(blink.vertices, rig.neutral + rig.displacement("eyeBlinkLeft"), atol=1e-4)
    assert blink.texture is not None


# ----- command line ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def registered_obj(tmp_path_factory, person):
    from facereg.registration.dataset import save_registration

    path = tmp_path_factory.mktemp("rig") / "person.registered.obj"
    save_registration(path, person["registration"])
    return path


def test_rig_command_writes_a_glb_with_arkit_morph_targets(registered_obj, rigs, tmp_path):
    from typer.testing import CliRunner

    from facereg.cli import app
    from facereg.export import read_glb_morphs

    out = tmp_path / "rig.glb"
    result = CliRunner().invoke(app, ["rig", str(registered_obj), "-o", str(out), "--frame", "scan"])
    assert result.exit_code == 0, result.output
    assert "51 shapes (arkit)" in result.stderr and "note: tongueOut absent" in result.stderr
    glb = read_glb_morphs(out)
    assert glb.target_names == rigs["arkit"].names
    # the GLB splits no vertex here (no UVs): row i is registered vertex i, then the mouth bag's
    # vertices (the exports' inner-mouth surface), which follow the lips in every shape
    n = rigs["arkit"].vertex_count if hasattr(rigs["arkit"], "vertex_count") else len(rigs["arkit"].neutral)
    assert glb.displacements.shape[1] > n
    np.testing.assert_allclose(glb.displacements[:, :n], rigs["arkit"].displacements, atol=2e-3)   # float32 metres
    from tests.export.test_gltf import validate

    report = validate(out)
    assert report["errors"] == 0 and report["warnings"] == 0, report["messages"]
    assert report["info"]["hasMorphTargets"] is True


@pytest.mark.parametrize("arguments, message", [
    (["rig", "{missing}", "-o", "{out}.glb"], "file not found; give the registered neutral"),
    (["rig", "{obj}", "-o", "{out}.txt"], "unsupported output '.txt'; give RIG.glb or a folder"),
    (["rig", "{obj}", "-o", "{out}.glb", "--names", "facs"], "unknown --names 'facs'; use arkit or ict"),
    (["rig", "{plain}", "-o", "{out}.glb"], "in no shipped registered topology"),
])
def test_rig_command_bad_input_is_one_line_exit_2(arguments, message, registered_obj, tmp_path):
    from typer.testing import CliRunner

    from facereg.cli import app

    plain = tmp_path / "plain.obj"
    plain.write_text("v 0 0 0\nv 10 0 0\nv 0 10 0\nv 10 10 0\nf 1 2 3\nf 2 4 3\n")
    values = dict(missing=tmp_path / "missing.obj", out=tmp_path / "rig", obj=registered_obj, plain=plain)
    result = CliRunner().invoke(app, [a.format(**values) for a in arguments])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines
