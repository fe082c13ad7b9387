"""`facereg batch` on a real distributed.LocalCluster: mixed formats and units, a corrupt scan, resume, --force."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("distributed")

from facereg.datasets.batch import default_model, find_scans, run_batch  # noqa: E402
from facereg.errors import DatasetError  # noqa: E402
from facereg.io import save_mesh  # noqa: E402
from facereg.io.landmarks import Landmarks, write_landmarks  # noqa: E402
from facereg.io.outputs import OutputError  # noqa: E402
from facereg.mesh import FaceMesh  # noqa: E402
from facereg.registration import load_base  # noqa: E402
from facereg.registration.dataset import open_registered  # noqa: E402
from facereg.schemes import SCHEMES, schematic_ibug68_mm  # noqa: E402

LEVELS = 1


def plane(half_mm=100.0, step_mm=5.0) -> FaceMesh:
    ticks = np.arange(-half_mm, half_mm + step_mm / 2, step_mm)
    x, y = np.meshgrid(ticks, ticks)
    vertices = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    k = len(ticks)
    i, j = np.meshgrid(np.arange(k - 1), np.arange(k - 1))
    a = (j * k + i).ravel()
    faces = np.vstack([np.column_stack([a, a + 1, a + k + 1]), np.column_stack([a, a + k + 1, a + k])])
    return FaceMesh(vertices, faces)


def plane_landmarks(shift_mm=0.0) -> Landmarks:
    scheme = SCHEMES[load_base("ibug68").scheme]
    flat = schematic_ibug68_mm()[list(scheme.ibug_index)] + [shift_mm, 0.0]
    return Landmarks.from_scheme("ibug68", np.column_stack([flat, np.zeros(len(flat))]))


def make_study(root, *, corrupt=True):
    """Three people: an OBJ in mm (.landmarks.json), an OBJ in metres (.pp in metres), a PLY (.ljson);
    with `corrupt`, a fourth scan in the middle is a broken OBJ."""
    mesh = plane()
    (root / "anna").mkdir(parents=True)
    save_mesh(root / "anna" / "neutral.obj", mesh)
    write_landmarks(root / "anna" / "neutral.landmarks.json", plane_landmarks())
    (root / "bert").mkdir()
    save_mesh(root / "bert" / "neutral.obj", mesh.with_vertices(mesh.vertices / 1000.0))
    write_landmarks(root / "bert" / "neutral.pp", plane_landmarks(1.5), unit="m")
    if corrupt:
        (root / "bert" / "smile.obj").write_text("v 1 2\nf 1 2 9\n")
        write_landmarks(root / "bert" / "smile.landmarks.json", plane_landmarks())
    (root / "cleo").mkdir()
    save_mesh(root / "cleo" / "neutral.ply", mesh)
    write_landmarks(root / "cleo" / "neutral.ljson", plane_landmarks(-2.0))


def outputs(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.suffix in (".npy", ".obj", ".json") and p.name not in ("manifest.json", "report.json")
            and not p.name.startswith(".")}


@pytest.fixture(scope="module")
def first_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("batch")
    make_study(root / "scans")
    lines = []
    result = run_batch(root / "scans", root / "out", levels=LEVELS, workers=2, processes=False,
                       on_record=lambda record, done, total: lines.append((record["status"], done, total)))
    return root, result, lines


def test_mixed_units_formats_and_a_corrupt_scan(first_run):
    root, result, lines = first_run
    assert sorted(s for s, _, _ in lines) == ["failed", "ok", "ok", "ok"] and lines[-1][1:] == (4, 4)
    by_key = {f"{r['person']}/{r['expression']}": r for r in result.records}
    assert by_key["bert/smile"]["status"] == "failed"
    assert by_key["bert/smile"]["reason"].startswith(str(root / "scans" / "bert" / "smile.obj"))
    assert "\n" not in by_key["bert/smile"]["reason"]
    assert by_key["bert/neutral"]["unit"] == "m" and by_key["anna/neutral"]["unit"] == "mm"
    registered = open_registered(root / "out")
    assert registered.scans == (("anna", "neutral"), ("bert", "neutral"), ("cleo", "neutral"))
    anna, bert, cleo = (registered.vertices(p, "neutral") for p in ("anna", "bert", "cleo"))
    # Same plane, landmarks shifted by +1.5 mm (given in metres: files rounded to 1 um) and -2 mm:
    # every vertex follows.
    assert np.allclose(bert - anna, [1.5, 0.0, 0.0], atol=1e-3)
    assert np.allclose(cleo - anna, [-2.0, 0.0, 0.0], atol=1e-6)
    for person in ("anna", "bert", "cleo"):
        assert (root / "out" / person / "neutral.landmarks.json").is_file()
        assert (root / "out" / person / "neutral.reg.npz").is_file()
    assert not (root / "out" / "bert" / "smile.npy").exists()
    report = json.loads((root / "out" / "report.json").read_text())
    assert report["counts"] == {"ok": 3, "failed": 1, "refused": 0, "error": 0}
    assert report["records"][0]["expression"] == "smile"     # worst first
    page = (root / "out" / "report.html").read_text()
    assert "smile" in page and page.count("<svg") == 3          # coverage, alignment, time histograms
    for person in ("anna", "bert", "cleo"):
        for suffix in (".thumb-scan.png", ".thumb-face.png"):
            assert f'src="{person}/neutral{suffix}"' in page
            picture = np.asarray(Image.open(root / "out" / person / f"neutral{suffix}"))
            assert picture.shape == (128, 128, 3) and (picture != 255).any()   # something drawn
    # same plane, landmarks moved rigidly: the same alignment score
    scores = [by_key[f"{p}/neutral"]["alignment_mm"] for p in ("anna", "bert", "cleo")]
    assert np.allclose(scores, scores[0], atol=1e-3) and scores[0] > 0
    manifest = json.loads((root / "out" / "manifest.json").read_text())
    assert [f["expression"] for f in manifest["failures"]] == ["smile"]
    assert all(len(r["hash"]) == 64 for r in manifest["scans"])


def test_rerun_skips_unchanged_and_redoes_changed_and_force(first_run):
    root, result, _ = first_run
    before = outputs(root / "out")
    second = run_batch(root / "scans", root / "out", levels=LEVELS, workers=1, processes=False)
    # unchanged inputs, unchanged outcome: everything skipped (the corrupt scan too), outputs unchanged
    assert second.skipped == ["anna/neutral", "bert/neutral", "bert/smile", "cleo/neutral"] and second.done == []
    assert [r["status"] for r in second.records] == ["ok", "ok", "failed", "ok"]
    assert outputs(root / "out") == before
    # a changed landmark file changes that scan's hash only
    write_landmarks(root / "scans" / "cleo" / "neutral.ljson", plane_landmarks(-1.0))
    third = run_batch(root / "scans", root / "out", levels=LEVELS, workers=1, processes=False)
    assert third.done == ["cleo/neutral"]
    cleo = open_registered(root / "out").vertices("cleo", "neutral")
    assert np.allclose(cleo - open_registered(root / "out").vertices("anna", "neutral"), [-1.0, 0, 0], atol=1e-6)
    forced = run_batch(root / "scans", root / "out", levels=LEVELS, workers=1, processes=False, force=True)
    assert forced.skipped == [] and len(forced.done) == 4


def test_worker_processes_and_flat_pattern(tmp_path):
    mesh = plane()
    flat = tmp_path / "flat"
    flat.mkdir()
    for person, shift in (("p1", 0.0), ("p2", 3.0)):
        save_mesh(flat / f"{person}_neutral.obj", mesh)
        landmarks = plane_landmarks(shift)
        # p2: a scanner's ground truth, one landmark hidden from it but positioned: kept, not refused
        hidden = np.arange(len(landmarks.names)) == (0 if person == "p2" else -1)
        landmarks = dataclasses.replace(landmarks, extras={"visible": ~hidden})
        write_landmarks(flat / f"{person}_neutral.landmarks.json", landmarks)
    scans = find_scans(flat, pattern="{person}_{expression}.obj")
    assert [(s.person, s.expression) for s in scans] == [("p1", "neutral"), ("p2", "neutral")]
    result = run_batch(flat, tmp_path / "out", pattern="{person}_{expression}.obj", levels=LEVELS, workers=2,
                       processes=True, write_obj=False)
    assert [r["status"] for r in result.records] == ["ok", "ok"]
    registered = open_registered(tmp_path / "out")
    assert np.allclose(registered.vertices("p2", "neutral") - registered.vertices("p1", "neutral"),
                       [3.0, 0, 0], atol=1e-6)


def test_refusals_before_any_work(tmp_path):
    make_study(tmp_path / "scans", corrupt=False)
    with pytest.raises(OutputError, match="inside the input folder"):
        run_batch(tmp_path / "scans", tmp_path / "scans" / "out", levels=LEVELS)
    (tmp_path / "scans" / "cleo" / "neutral.ljson").unlink()
    # a scan without landmarks: automatic from the first neutral with a landmark file
    assert default_model(find_scans(tmp_path / "scans")).key == "anna/neutral"
    for path in tmp_path.glob("scans/*/neutral.*"):
        if path.suffix in (".json", ".pp"):
            path.unlink()
    with pytest.raises(DatasetError, match="no scan has a landmark file beside it .*give --model and "
                                           "--model-landmarks"):
        run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS)
    with pytest.raises(DatasetError, match="unknown --landmarks 'truth'; use given or auto"):
        run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, landmarks="truth")
    with pytest.raises(DatasetError, match="^unknown --detector 'opencv'; use one of auto, none, dlib, dlib-ibug$"):
        run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, detector="opencv")
    with pytest.raises(DatasetError, match=r"use \{person\} and \{expression\}"):
        find_scans(tmp_path / "scans", pattern="{name}.obj")
    assert not (tmp_path / "out").exists()


def test_ctrl_c_keeps_finished_scans_and_the_same_command_resumes(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    from processes import RUNNER, SRC

    make_study(tmp_path / "scans", corrupt=False)
    argv = ["batch", tmp_path / "scans", "--out", tmp_path / "out", "--levels", LEVELS, "--workers", 1]
    env = dict(os.environ, PYTHONPATH=SRC, FACEREG_TEST_BATCH_DELAY="1.5")
    process = subprocess.Popen([sys.executable, "-c", RUNNER, *map(str, argv)], env=env, stderr=subprocess.PIPE,
                               stdout=subprocess.DEVNULL, text=True)
    lines = []
    for line in process.stderr:        # wait for the first finished scan
        lines.append(line)
        if line.startswith("[1/3]"):
            break
    started = time.monotonic()
    process.send_signal(signal.SIGINT)
    rest = process.stderr.read()
    process.stderr.close()
    process.wait(timeout=60)
    stopped_s = time.monotonic() - started
    assert process.returncode == 130, "".join(lines) + rest
    assert rest.strip().splitlines()[-1].endswith("run the same command again to resume"), rest
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    finished = [f"{r['person']}/{r['expression']}" for r in manifest["scans"]]
    assert 1 <= len(finished) < 3 and manifest["failures"] == []
    assert not [p for p in (tmp_path / "out").rglob(".facereg-tmp-*")]
    print(f"stopped {stopped_s:.2f} s after SIGINT")
    resumed = run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, workers=1, processes=False)
    assert resumed.skipped == finished and len(resumed.done) == 3 - len(finished)
    whole = run_batch(tmp_path / "scans", tmp_path / "whole", levels=LEVELS, workers=1, processes=False)
    assert [r["status"] for r in whole.records] == ["ok"] * 3
    assert outputs(tmp_path / "out") == outputs(tmp_path / "whole")


def test_existing_cluster_through_its_scheduler_address(tmp_path, monkeypatch):
    from distributed import LocalCluster

    import facereg.datasets.batch as batch

    monkeypatch.setattr(batch, "CONNECT_TIMEOUT", "1s")
    make_study(tmp_path / "scans", corrupt=False)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None,
                      scheduler_kwargs={"dashboard_address": "127.0.0.1:0"}) as cluster:
        result = run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, scheduler=cluster.scheduler_address)
        assert [r["status"] for r in result.records] == ["ok"] * 3
        assert len(cluster.scheduler.workers) == 1       # the user's cluster is left running
    with pytest.raises(DatasetError, match="--scheduler tcp://127.0.0.1:9: cannot connect"):
        run_batch(tmp_path / "scans", tmp_path / "out2", levels=LEVELS, scheduler="tcp://127.0.0.1:9")


def test_csv_manifest_with_units_through_the_cli_json_and_quiet(tmp_path):
    from typer.testing import CliRunner

    from facereg.cli import app

    make_study(tmp_path / "scans", corrupt=False)
    # bert's scan in metres, said by the manifest (not guessed), and a landmark file elsewhere
    (tmp_path / "marks").mkdir()
    (tmp_path / "scans" / "bert" / "neutral.pp").rename(tmp_path / "marks" / "b.pp")
    (tmp_path / "study.csv").write_text("scan,person,expression,landmarks,unit\n"
                                        "scans/anna/neutral.obj,anna,neutral,,\n"
                                        "scans/bert/neutral.obj,bert,rest,marks/b.pp,m\n"
                                        "\n"
                                        "scans/cleo/neutral.ply,,,,mm\n")
    scans = find_scans(tmp_path / "study.csv")
    assert [(s.key, s.unit, s.landmarks.name) for s in scans] == [
        ("anna/neutral", None, "neutral.landmarks.json"), ("bert/rest", "m", "b.pp"),
        ("cleo/neutral", "mm", "neutral.ljson")]
    result = CliRunner().invoke(app, ["batch", str(tmp_path / "study.csv"), "--out", str(tmp_path / "out"),
                                      "--levels", str(LEVELS), "--workers", "1", "--json", "--quiet"])
    assert result.exit_code == 0, result.output
    assert result.stderr == ""
    said = json.loads(result.stdout)
    assert said["ok"] and said["counts"] == {"ok": 3, "failed": 0, "refused": 0, "error": 0}
    assert said["done"] == ["anna/neutral", "bert/rest", "cleo/neutral"] and said["model"] is None
    assert said["messages"][-1].endswith("3 of 3 scans registered; report " + str(tmp_path / "out" / "report.json"))
    registered = open_registered(tmp_path / "out")
    assert np.allclose(registered.vertices("bert", "rest") - registered.vertices("anna", "neutral"),
                       [1.5, 0.0, 0.0], atol=1e-3)
    # mistakes in the manifest name its line
    (tmp_path / "bad.csv").write_text("scan,unit\nscans/anna/neutral.obj,inch\n")
    with pytest.raises(DatasetError, match=r"bad.csv:2: unknown unit 'inch'; use one of m, cm, mm, um"):
        find_scans(tmp_path / "bad.csv")
    (tmp_path / "bad.csv").write_text("path\nscans/anna/neutral.obj\n")
    with pytest.raises(DatasetError, match="no 'scan' column in the header row"):
        find_scans(tmp_path / "bad.csv")
    (tmp_path / "bad.csv").write_text("scan\nscans/anna/missing.obj\n")
    failed = CliRunner().invoke(app, ["batch", str(tmp_path / "bad.csv"), "--out", str(tmp_path / "out2"), "--json"])
    assert failed.exit_code == 2
    assert json.loads(failed.stdout) == {
        "command": "batch", "ok": False, "exit_code": 2, "messages": [],
        "error": f"{tmp_path / 'bad.csv'}:2: scan scans/anna/missing.obj not found (paths are relative to the "
                 "CSV's folder)"}


def test_correct_batch_reviews_the_output_worst_first_and_the_next_run_uses_the_corrections(tmp_path):
    from facereg.viewer.batch import find_batch_items

    make_study(tmp_path / "scans")
    run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, workers=1, processes=False)
    items = find_batch_items(tmp_path / "out")
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    ok_order = [f"{r['person']}/{r['expression']}" for r in report["records"] if r["status"] == "ok"]
    # the broken scan has no landmarks used but its own file: reviewed first, as the report lists it
    assert [f"{i.mesh_path.parent.name}/{i.mesh_path.stem}" for i in items] == ["bert/smile"] + ok_order
    assert items[0].landmarks_path == tmp_path / "scans" / "bert" / "smile.landmarks.json"
    bert = next(i for i in items if i.mesh_path == tmp_path / "scans" / "bert" / "neutral.obj")
    assert bert.landmarks_path == tmp_path / "out" / "bert" / "neutral.landmarks.json" and bert.unit == "m"
    assert bert.out_path == tmp_path / "out" / "bert" / "neutral.corrected.json"
    # a correction saved for cleo: the next run redoes cleo only, with it
    write_landmarks(tmp_path / "out" / "cleo" / "neutral.corrected.json", plane_landmarks(-3.0))
    again = run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, workers=1, processes=False)
    assert again.done == ["cleo/neutral"]
    registered = open_registered(tmp_path / "out")
    assert np.allclose(registered.vertices("cleo", "neutral") - registered.vertices("anna", "neutral"),
                       [-3.0, 0, 0], atol=1e-6)
    # other settings start the folder afresh, keeping the corrections
    run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS + 1, workers=1, processes=False)
    assert (tmp_path / "out" / "cleo" / "neutral.corrected.json").is_file()


def test_automatic_landmarks_that_find_no_plausible_face_are_refused_not_registered(tmp_path, ict_archive):
    """A batch with automatic landmarks hands a scan on only when `facereg landmark` would: a
    sphere among the scans (no face on it) is recorded 'refused' with the landmarker's reason, and
    nothing is written for it. (Before, the batch registered whatever the matcher returned: on the
    default synthetic database 4 of 210 profile scans were registered 'ok' with landmarks 60-130 mm
    off.)"""
    import sys
    from pathlib import Path

    import trimesh

    sys.path.insert(0, str(Path(__file__).parents[1] / "landmarks"))
    from synthetic import ict_face

    face, face_landmarks = ict_face(5)
    scans = tmp_path / "scans"
    (scans / "anna").mkdir(parents=True)
    save_mesh(scans / "anna" / "neutral.obj", face)
    write_landmarks(scans / "anna" / "neutral.landmarks.json", face_landmarks)
    (scans / "ball").mkdir()
    sphere = trimesh.creation.icosphere(4, radius=90.0)
    save_mesh(scans / "ball" / "neutral.obj", FaceMesh(sphere.vertices, sphere.faces))
    result = run_batch(scans, tmp_path / "out", levels=LEVELS, workers=1, processes=False, landmarks="auto")
    records = {r["person"]: r for r in result.records}
    assert records["anna"]["status"] == "ok"
    assert records["ball"]["status"] == "refused", records["ball"]
    assert "no plausible face" in records["ball"]["reason"] or "no face found" in records["ball"]["reason"]
    assert not (tmp_path / "out" / "ball" / "neutral.obj").exists()


def test_a_worker_reads_the_landmark_model_once_and_again_after_it_changed(tmp_path, monkeypatch):
    """Every scan of a batch is matched against one model: a worker keeps it (and what is memoised
    on it) for its next scans, and reads it again once its files changed."""
    from facereg.datasets import batch

    monkeypatch.setenv("FACEREG_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(batch, "_MODELS", {})
    mesh_path, landmarks_path = tmp_path / "model.ply", tmp_path / "model.json"
    save_mesh(mesh_path, plane())
    write_landmarks(landmarks_path, plane_landmarks(), unit="mm")
    task = {"model": str(mesh_path), "model_landmarks": str(landmarks_path), "model_unit": "mm"}
    mesh, landmarks = batch._landmark_model(task)
    again, landmarks_again = batch._landmark_model(dict(task))
    assert again is mesh and landmarks_again is landmarks
    write_landmarks(landmarks_path, plane_landmarks(shift_mm=2.0), unit="mm")   # edited between two runs
    changed_mesh, changed = batch._landmark_model(task)
    assert changed_mesh is not mesh
    assert np.allclose(changed.positions[:, 0], landmarks.positions[:, 0] + 2.0)
    save_mesh(mesh_path, plane(half_mm=90.0))
    assert batch._landmark_model(task)[0].vertex_count < mesh.vertex_count


def test_the_detector_option_reaches_every_automatic_scan_and_is_part_of_its_hash(tmp_path, monkeypatch):
    """`--detector` goes to the matcher of each automatic scan (decided once: 'auto' is 'dlib' when
    installed, else 'none'), is recorded in the manifest, and a run with another detector redoes
    the automatic scans only (the model's given landmarks stay)."""
    from facereg.landmarks import detect2d, match

    seen = []
    real = match.match_landmarks

    def matcher(model, model_landmarks, mesh, *, detector="none", **options):
        seen.append(detector)
        return real(model, model_landmarks, mesh, **options)    # the structural result: no dlib needed

    monkeypatch.setattr(match, "match_landmarks", matcher)
    monkeypatch.setattr(detect2d, "detector_installed", lambda: True)
    make_study(tmp_path / "scans", corrupt=False)
    first = run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, workers=1, processes=False,
                      landmarks="auto")
    assert seen == ["none", "none"] and len(first.done) == 3
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["detector"] == "none"
    again = run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, workers=1, processes=False,
                      landmarks="auto", detector="auto")
    assert seen[2:] == ["dlib", "dlib"] and len(again.done) == 2 and again.skipped == ["anna/neutral"]
    assert json.loads((tmp_path / "out" / "manifest.json").read_text())["detector"] == "dlib"
    monkeypatch.setattr(detect2d, "detector_installed", lambda: False)
    with pytest.raises(DatasetError, match=r"^--detector dlib needs dlib and its 68-point model: "
                                           r"pip install 'facereg\[detector\]'$"):
        run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, landmarks="auto", detector="dlib")
