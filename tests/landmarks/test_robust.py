"""Landmarking scans that are not framed like the model: any pose, whole heads, no texture; runs
that cannot find a face exit 3 and write nothing."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from facereg.cli import app
from facereg.io import load_mesh, save_mesh
from facereg.io.landmarks import read_landmarks, write_landmarks
from facereg.landmarks.match import match_landmarks, require_plausible
from facereg.mesh import FaceMesh

sys.path.insert(0, str(Path(__file__).parent))
from heads import ict_head  # noqa: E402
from synthetic import ict_face, pose_matrix  # noqa: E402

runner = CliRunner()


@pytest.fixture(scope="module")
def model():
    return ict_face(5)


@pytest.fixture(scope="module")
def head():
    return ict_head(2, "joy", holes=3, rng=1)


def test_whole_head_any_pose_lands_where_the_unrotated_run_does(model, head):
    """60 deg yaw / 30 deg roll between model and input, whole head, no texture: the same points
    as on the unrotated head (moved with it), within 3 mm on average (measured 1.2-1.4 mm mean, median
    0-0.4 mm, max 5.3 mm at an inner-lip point: the similarity fits differ by ~1 mm, two nearby
    optima of the trimmed ICP), and near the truth."""
    scan, truth = head
    plain = match_landmarks(*model, scan)
    pose = pose_matrix(60.0, 0.0, 30.0, (120.0, -40.0, 300.0))
    turned = match_landmarks(*model, scan.transformed(pose))
    moved = plain.landmarks.positions @ pose[:3, :3].T + pose[:3, 3]
    shift = np.linalg.norm(turned.landmarks.positions - moved, axis=1)
    assert shift.mean() < 3.0 and np.median(shift) < 3.0 and shift.max() < 6.0, shift
    assert turned.plausibility.plausible
    assert np.linalg.norm(plain.landmarks.positions - truth.positions, axis=1).mean() < 6.0


@pytest.mark.parametrize("yaw, pitch, roll", [(-70.0, 20.0, -35.0), (45.0, -35.0, 20.0)])
def test_geometry_only_whole_head_extreme_poses(model, yaw, pitch, roll):
    """Untextured whole heads at the edge of the pose range: no catastrophic run (mean < 8 mm;
    the old facing-direction start put these 100-170 mm off, on the scalp)."""
    scan, truth = ict_head(7, "neutral", yaw_deg=yaw, pitch_deg=pitch, roll_deg=roll, holes=2, rng=3)
    assert not scan.has_texture
    result = match_landmarks(*model, scan)
    assert result.plausibility.plausible
    assert np.linalg.norm(result.landmarks.positions - truth.positions, axis=1).mean() < 8.0


def _non_faces():
    sphere = trimesh.creation.icosphere(4, radius=90.0)
    cube = trimesh.creation.box((160.0, 160.0, 160.0)).subdivide().subdivide().subdivide()
    face, landmarks = ict_face(3)
    centres = face.vertices[face.faces].mean(axis=1)
    patch = face.faces[np.linalg.norm(centres - landmarks.positions[30], axis=1) < 15.0]
    return {"sphere": FaceMesh(vertices=sphere.vertices, faces=sphere.faces),
            "cube": FaceMesh(vertices=cube.vertices, faces=cube.faces),
            "patch": FaceMesh(vertices=face.vertices, faces=patch)}


@pytest.mark.parametrize("name", ["sphere", "cube", "patch"])
def test_non_face_exits_3_with_one_line_and_writes_nothing(tmp_path, model, name):
    mesh = _non_faces()[name]
    scan_path = tmp_path / f"{name}.ply"
    save_mesh(scan_path, mesh)
    model_path, model_lm_path = tmp_path / "model.ply", tmp_path / "model.json"
    save_mesh(model_path, model[0])
    write_landmarks(model_lm_path, model[1])
    out = tmp_path / "out.json"
    result = runner.invoke(app, ["landmark", str(scan_path), "--model", str(model_path), "--model-landmarks",
                                 str(model_lm_path), "-o", str(out), "--unit", "mm", "--model-unit", "mm"])
    assert result.exit_code == 3, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {scan_path}: no ")
    assert "--hint" in lines[0] and "facereg correct" in lines[0]
    assert not out.exists()


def test_visible_flag_marks_points_over_a_hole(model):
    """A hole cut around the nose tip: the tip is not visible (and not snapped onto the hole's
    border); the eyes and mouth corners stay visible; the flag survives the JSON file."""
    face, truth = ict_face(8)
    centres = face.vertices[face.faces].mean(axis=1)
    holed = FaceMesh(vertices=face.vertices, faces=face.faces[np.linalg.norm(centres - truth.positions[30], axis=1) > 9.0],
                     uv=face.uv, face_uv=face.face_uv[np.linalg.norm(centres - truth.positions[30], axis=1) > 9.0],
                     texture=face.texture)
    result = match_landmarks(*model, holed)
    visible = result.landmarks.extras["visible"]
    assert not visible[30]
    assert visible[[36, 39, 42, 45, 48, 54]].all()
    assert holed.closest_points(result.landmarks.positions[[30]]).distance_mm[0] > 2.0
    assert np.linalg.norm(result.landmarks.positions[30] - truth.positions[30]) < 6.0


def test_visible_flag_round_trips_json(tmp_path, model):
    result = match_landmarks(*model, ict_face(4)[0])
    path = write_landmarks(tmp_path / "lm.json", result.landmarks)
    assert np.array_equal(read_landmarks(path).extras["visible"], result.landmarks.extras["visible"])


def test_hint_fixes_the_start(model, head):
    """Three points (right and left inner eye corner, nose tip) start the alignment."""
    scan, truth = head
    pose = pose_matrix(-50.0, 25.0, 30.0, (0.0, 80.0, 0.0))
    turned = scan.transformed(pose)
    hint = truth.positions[[39, 42, 30]] @ pose[:3, :3].T + pose[:3, 3] + [[2.0, -1.0, 1.0]]
    result = match_landmarks(*model, turned, hint=hint)
    moved = truth.positions @ pose[:3, :3].T + pose[:3, 3]
    assert result.plausibility.plausible and result.tried == 1
    assert np.linalg.norm(result.landmarks.positions - moved, axis=1).mean() < 6.0


def _meshmonk(shared_dir):
    folder = shared_dir / "data" / "meshmonk-demoface"
    if not folder.exists():
        pytest.skip(f"needs {folder}")
    return folder


def test_meshmonk_demo_face_from_james(shared_dir, menpo_dir):
    """A real head-and-shoulders capture (spikes, holes, no texture) from james: its five marked
    points (iBUG 39, 42, 30, 48, 54) within 5 mm mean (measured 2.8-3.5 mm; 78 mm before)."""
    from facereg.io.landmarks import read_landmarks_on

    folder = _meshmonk(shared_dir)
    james = load_mesh(menpo_dir / "james.obj")
    james_lm = read_landmarks_on(menpo_dir / "james.ljson", james)
    scan = load_mesh(folder / "DemoFace_10K.obj")
    truth = np.loadtxt(folder / "DemoFaceLandmarks.csv", delimiter=",")
    for pose in (np.eye(4), pose_matrix(-60.0, 15.0, 30.0, (0.0, 0.0, 100.0))):
        result = match_landmarks(james, james_lm, scan.transformed(pose))
        found = result.landmarks.positions[[39, 42, 30, 48, 54]]
        error = np.linalg.norm(found - (truth @ pose[:3, :3].T + pose[:3, 3]), axis=1)
        assert result.plausibility.plausible
        assert error.mean() < 5.0 and error.max() < 8.0, error


def test_cli_same_points_in_metres_and_as_ply(tmp_path, model, head):
    """Re-unit (the same scan written in metres) and re-format (a PLY copy) change nothing."""
    scan, _ = head
    model_path, model_lm_path = tmp_path / "model.ply", tmp_path / "model.json"
    save_mesh(model_path, model[0])
    write_landmarks(model_lm_path, model[1])
    obj, ply, metres = tmp_path / "head.obj", tmp_path / "head.ply", tmp_path / "head_m.ply"
    save_mesh(obj, scan)
    save_mesh(ply, scan)
    save_mesh(metres, scan.with_vertices(scan.vertices / 1000.0))
    found = {}
    for path, unit in ((obj, "mm"), (ply, "mm"), (metres, "m")):
        out = tmp_path / f"{path.stem}_{path.suffix[1:]}.json"
        result = runner.invoke(app, ["landmark", str(path), "--model", str(model_path), "--model-landmarks",
                                     str(model_lm_path), "-o", str(out), "--unit", unit, "--model-unit", "mm"])
        assert result.exit_code == 0, result.output
        assert "not visible" in result.stderr and "of the model face on the scan" in result.stderr
        data = json.loads(out.read_text())
        assert all("visible" in entry and "fit_coverage" in entry for entry in data["landmarks"])
        found[path.name] = read_landmarks(out, unit="mm").positions
    assert np.abs(found["head.obj"] - found["head.ply"]).max() < 0.5
    assert np.abs(found["head.obj"] - found["head_m.ply"]).max() < 0.5


def _wide_bench_scan(folder, subject: int, expression: str):
    """One scan of the widened benchmark database (seed 0, 32 people: bench/landmarks_wide.py),
    made alone; returns (mesh, truth landmarks)."""
    from facereg.datasets.synth import WIDE, SynthParams, _synthesize_scan

    params = SynthParams(subjects=32, seed=0, **WIDE)
    _synthesize_scan(str(folder), params, subject, params.expressions.index(expression), (12, 15))
    stem = folder / f"s{subject:02d}" / expression
    return load_mesh(stem.with_suffix(".obj"), unit="mm"), read_landmarks(stem.with_suffix(".landmarks.json"), unit="mm")


def test_profile_scan_from_a_shoulders_model_is_found_not_laid_on_the_scalp(tmp_path, ict_archive):
    """A formerly silently wrong pair of the widened benchmark (s10 neutral, head and shoulders ->
    s10 disgust, profile at 56 deg yaw; 44 deg apart): the face was laid on the back of the head
    (NME 168 %) and passed as plausible. The nose at the profile's silhouette is no protruding
    nose-tip candidate; the turned facing-direction starts find it (measured NME 1.8 %)."""
    model_mesh, model_lm = _wide_bench_scan(tmp_path, 10, "neutral")
    scan, truth = _wide_bench_scan(tmp_path, 10, "disgust")
    result = match_landmarks(model_mesh, model_lm, scan)
    seen = np.asarray(truth.extras["visible"], dtype=bool)
    error = np.linalg.norm(result.landmarks.positions - truth.positions, axis=1)[seen]
    assert result.plausibility.plausible
    assert error.mean() < 5.0, error


def test_upside_down_face_near_the_bounds_does_not_end_the_search(tmp_path, ict_archive):
    """The widened benchmark's one catastrophic run of the 409 (s31 neutral, profile -> s31
    disgust, face only, no colour; 77 deg apart): the best-fitting start laid the model upside
    down and passed the plausibility bounds narrowly (configuration 0.119, NME 130 %). A run that
    close to the bounds now lets the other starts run; the least distorted one is the face."""
    model_mesh, model_lm = _wide_bench_scan(tmp_path, 31, "neutral")
    scan, truth = _wide_bench_scan(tmp_path, 31, "disgust")
    result = require_plausible(match_landmarks(model_mesh, model_lm, scan))
    seen = np.asarray(truth.extras["visible"], dtype=bool)
    error = np.linalg.norm(result.landmarks.positions - truth.positions, axis=1)[seen]
    assert np.median(error) < 3.0, error


def test_a_collapsing_icp_step_is_no_crash(tmp_path, ict_archive):
    """s03 neutral (profile) -> s03 surprise (head and shoulders), 94 deg apart: a start's trimmed
    point-to-plane step collapsed the similarity's scale to 0 (ZeroDivisionError from the scale
    clamp). The ICP now stops at the last good matrix; the run ends with a result."""
    model_mesh, model_lm = _wide_bench_scan(tmp_path, 3, "neutral")
    scan, _ = _wide_bench_scan(tmp_path, 3, "surprise")
    result = match_landmarks(model_mesh, model_lm, scan)
    assert np.isfinite(result.landmarks.positions).all()


def test_plausibility_forgives_a_few_misplaced_points_not_a_distorted_face():
    """The rigid-part configuration distance is trimmed: three of 31 points put 30 mm off (occluded
    points snapped onto the wrong surface) stay plausible; the whole face stretched by half
    sideways does not."""
    from facereg.landmarks.plausibility import MAX_RIGID_SHAPE_DISTANCE, configuration_distances

    _, model_lm = ict_face(2)
    names, model = model_lm.names, model_lm.positions
    few = model.copy()
    few[[38, 39, 40]] += [30.0, 0.0, 10.0]
    stretched = model * [1.5, 1.0, 1.0]
    assert configuration_distances(names, model, model)[1] < 1e-6
    assert configuration_distances(names, few, model)[1] < 0.5 * MAX_RIGID_SHAPE_DISTANCE
    assert configuration_distances(names, stretched, model)[1] > MAX_RIGID_SHAPE_DISTANCE
    hidden = np.ones(len(names), dtype=bool)
    hidden[[38, 39, 40]] = False   # not visible: left out of both distances
    whole, rigid = configuration_distances(names, few, model, hidden)
    assert whole < 1e-6 and rigid < 1e-6


def _seen_from_the_camera(face: FaceMesh) -> FaceMesh:
    """What a camera far along +z scans of `face`: the triangles facing it whose centre it sees."""
    centres = face.vertices[face.faces].mean(axis=1)
    hits = face.cast_rays(centres + [0.0, 0.0, 1000.0], np.tile([0.0, 0.0, -1.0], (len(centres), 1)))
    keep = (face.face_normals[:, 2] > 0.0) & (hits.face_index == np.arange(len(centres)))
    return FaceMesh(vertices=face.vertices, faces=face.faces[keep], uv=face.uv, face_uv=face.face_uv[keep],
                    texture=face.texture)


def test_visible_flag_on_a_profile_scan_and_a_frontal_one(model):
    """Turned 60 deg, the far side's jaw, brow end and eye corners are not visible (no surface there,
    or only a surface facing another way: the nose's side); every point flagged visible is near
    its truth. Frontal, all 68 are visible."""
    face, truth = ict_face(2, "joy", pose=pose_matrix(60.0, 0.0, 0.0))
    result = match_landmarks(*model, _seen_from_the_camera(face))
    visible = result.landmarks.extras["visible"]
    far_side = [9, 10, 11, 12, 13, 14, 15, 16, 24, 25, 26, 42, 45]
    assert not visible[far_side].any(), np.flatnonzero(visible[far_side])
    error = np.linalg.norm(result.landmarks.positions - truth.positions, axis=1)
    assert error[visible].max() < 10.0
    frontal = match_landmarks(*model, ict_face(2, "joy")[0])
    assert frontal.landmarks.extras["visible"].all()


def test_landmarks_a_shoulders_model_did_not_see_are_found_on_its_mirror_side(tmp_path, ict_archive):
    """The widened benchmark's pair s22 neutral (head and shoulders) -> s22 anger (head and
    shoulders), 55 deg apart: 14 of the landmarks the input shows were not seen by the model's
    scanner (off its surface) and the deformation field only extrapolated them: 7.0 mm mean, 15 mm
    worst, 6 mismatches. With the model's far side filled in by its mirror image
    (facereg.landmarks.symmetry) measured 1.7 mm mean, 2.9 mm worst."""
    model_mesh, model_lm = _wide_bench_scan(tmp_path, 22, "neutral")
    scan, truth = _wide_bench_scan(tmp_path, 22, "anger")
    result = require_plausible(match_landmarks(model_mesh, model_lm, scan))
    unseen = np.asarray(truth.extras["visible"], dtype=bool) & ~np.asarray(model_lm.extras["visible"], dtype=bool)
    error = np.linalg.norm(result.landmarks.positions - truth.positions, axis=1)[unseen]
    assert unseen.sum() >= 10
    assert error.mean() < 3.5 and error.max() < 8.0, error


def test_smiling_mouth_corners_follow_the_input_lips_not_the_neutral_model(tmp_path, ict_archive):
    """The widened benchmark's pair s01 neutral (whole head) -> s01 joy (head and shoulders),
    protocol II, textured: the deformation kept most of the neutral mouth's width (point-to-plane
    has no pull along the skin), so the found smile was 50 mm wide against 64 mm and its corners
    10.9 and 9.7 mm off (7 mm inside, 3-4 mm below), both mismatches. Moving the corners to the
    ends of the input's lip colour (facereg.landmarks.mouth) measured 1.9 and 2.1 mm."""
    model_mesh, model_lm = _wide_bench_scan(tmp_path, 1, "neutral")
    scan, truth = _wide_bench_scan(tmp_path, 1, "joy")
    result = require_plausible(match_landmarks(model_mesh, model_lm, scan))
    error = np.linalg.norm(result.landmarks.positions - truth.positions, axis=1)
    assert error[[48, 54]].max() < 4.0, error[[48, 54]]


def test_register_dataset_auto_refuses_an_implausible_face(tmp_path, model):
    """The Python API's automatic dataset registration stops at a scan with no plausible face (as
    `facereg landmark` exits 3) instead of registering it into the dataset; nothing is written."""
    from facereg.errors import UntrustedResultError
    from facereg.registration.dataset import register_dataset

    scans = tmp_path / "scans" / "s00"
    scans.mkdir(parents=True)
    save_mesh(scans / "neutral.obj", model[0])
    write_landmarks(scans / "neutral.landmarks.json", model[1])
    save_mesh(scans / "sphere.obj", _non_faces()["sphere"])
    out = tmp_path / "reg"
    with pytest.raises(UntrustedResultError, match=r"s00/sphere: no plausible face found by automatic landmarking"):
        register_dataset(tmp_path / "scans", out, landmarks="auto", levels=1, workers=1, write_obj=False)
    assert not out.exists()


def _crop(mesh: FaceMesh, centre, radius_mm: float) -> FaceMesh:
    """The faces of `mesh` whose corners all lie within `radius_mm` of `centre` (texture kept)."""
    keep = (np.linalg.norm(mesh.vertices - centre, axis=1) < radius_mm)[mesh.faces].all(axis=1)
    used = np.unique(mesh.faces[keep])
    remap = np.full(mesh.vertex_count, -1)
    remap[used] = np.arange(len(used))
    return FaceMesh(mesh.vertices[used], remap[mesh.faces[keep]], uv=mesh.uv,
                    face_uv=None if mesh.face_uv is None else mesh.face_uv[keep], texture=mesh.texture)


def test_a_cropped_copy_of_a_real_scan_gives_the_same_landmarks(menpo_dir):
    """james cropped to a 120 mm ball around its face (ears, back of the head and neck gone, 45 % of
    its triangles kept) and matched from the template: most points land exactly where they land on
    the whole scan, and the error against james's own landmarks stays (measured: median 0.00, mean
    0.74, max 5.7 mm from the uncropped run, brows and one jaw point; 6.95 -> 7.06 mm from truth)."""
    from facereg.io.landmarks import read_landmarks_on

    james = load_mesh(menpo_dir / "james.obj")
    truth = read_landmarks_on(menpo_dir / "james.ljson", james)
    template = load_mesh(menpo_dir / "template.ply")
    template_lm = read_landmarks_on(menpo_dir / "template.ljson", template)
    cropped = _crop(james, np.nanmean(truth.positions, axis=0), 120.0)
    assert 0.3 < cropped.face_count / james.face_count < 0.6
    whole = match_landmarks(template, template_lm, james).landmarks
    crop = match_landmarks(template, template_lm, cropped).landmarks
    order = [list(truth.names).index(name) for name in whole.names]
    moved = np.linalg.norm(crop.positions - whole.positions, axis=1)
    assert np.median(moved) < 0.5 and moved.mean() < 2.0 and moved.max() < 12.0, moved
    error_whole = np.linalg.norm(whole.positions - truth.positions[order], axis=1).mean()
    error_crop = np.linalg.norm(crop.positions - truth.positions[order], axis=1).mean()
    assert error_crop < error_whole + 1.0, (error_whole, error_crop)
