"""`facereg batch --animate / --transfer-from`: per-person GLBs after the scans, recorded, resumable."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

pytest.importorskip("distributed")

from test_batch import LEVELS, plane, plane_landmarks  # noqa: E402

from facereg.datasets.batch import run_batch  # noqa: E402
from facereg.errors import DatasetError  # noqa: E402
from facereg.io import save_mesh  # noqa: E402
from facereg.io.landmarks import write_landmarks  # noqa: E402

MOUTH = list(range(48, 68))      # iBUG-68 mouth points (the plane's landmarks are in iBUG order)


def expression_landmarks(mouth_shift_mm: float):
    """The plane's landmarks with the mouth moved sideways: registration makes it an expression."""
    landmarks = plane_landmarks()
    positions = np.array(landmarks.positions)
    positions[MOUTH, 0] += mouth_shift_mm
    return dataclasses.replace(landmarks, positions=positions)


def make_people(root):
    """anna: neutral, smile, frown; bert: neutral, smile; cleo: neutral only; dora: smile only."""
    mesh = plane()
    for person, expressions in (("anna", {"neutral": 0.0, "smile": 4.0, "frown": -3.0}),
                                ("bert", {"neutral": 0.0, "smile": 2.0}), ("cleo", {"neutral": 0.0}),
                                ("dora", {"smile": 4.0})):
        (root / person).mkdir(parents=True)
        for expression, shift in expressions.items():
            save_mesh(root / person / f"{expression}.obj", mesh)
            write_landmarks(root / person / f"{expression}.landmarks.json", expression_landmarks(shift))


def glb_targets(path):
    import pygltflib

    gltf = pygltflib.GLTF2().load(str(path))
    primitive = gltf.meshes[0].primitives[0]
    return gltf.meshes[0].extras["targetNames"], len(primitive.targets), len(gltf.animations)


def steps_by_key(result):
    return {f"{r['person']}/{r['step']}" + (f"_from_{r['source']}" if r["step"] == "transfer" else ""): r
            for r in result.steps}


@pytest.fixture(scope="module")
def stepped(tmp_path_factory):
    root = tmp_path_factory.mktemp("steps")
    make_people(root / "scans")
    lines = []
    result = run_batch(root / "scans", root / "out", levels=LEVELS, workers=1, processes=False, write_obj=False,
                       animate=True, transfer_from="anna",
                       on_step=lambda record, done, total: lines.append((record["status"], done, total)))
    return root, result, lines


def test_animation_and_transfer_glbs_per_person(stepped):
    root, result, lines = stepped
    assert [r["status"] for r in result.records] == ["ok"] * 7
    steps = steps_by_key(result)
    assert sorted(steps) == ["anna/animate", "bert/animate", "bert/transfer_from_anna", "cleo/animate",
                             "cleo/transfer_from_anna", "dora/animate", "dora/transfer_from_anna"]
    assert len(lines) == 7 and lines[-1][1:] == (7, 7)
    # every registered expression from and back to neutral: one morph target each, animated
    assert glb_targets(root / "out" / "anna" / "animation.glb") == (["frown", "smile"], 2, 1)
    assert glb_targets(root / "out" / "bert" / "animation.glb") == (["smile"], 1, 1)
    # anna's expressions on bert's and cleo's neutral
    for person in ("bert", "cleo"):
        assert steps[f"{person}/transfer_from_anna"]["status"] == "ok"
        assert steps[f"{person}/transfer_from_anna"]["output"] == f"{person}/transfer_from_anna.glb"
        assert glb_targets(root / "out" / person / "transfer_from_anna.glb")[:2] == (["frown", "smile"], 2)
    assert not (root / "out" / "anna" / "transfer_from_anna.glb").exists()
    assert steps["cleo/animate"]["status"] == "skipped"
    assert steps["cleo/animate"]["reason"] == "cleo: no registered expression besides neutral; nothing to animate"
    assert steps["dora/animate"]["reason"] == "dora: no registered neutral; the animation starts and ends on it"
    assert steps["dora/transfer_from_anna"]["status"] == "skipped"
    assert not (root / "out" / "cleo" / "animation.glb").exists() and not list((root / "out" / "dora").glob("*.glb"))
    assert all(r["time_s"] is not None for r in result.steps)
    manifest = json.loads((root / "out" / "manifest.json").read_text())
    assert manifest["person_steps"] == result.steps
    report = json.loads((root / "out" / "report.json").read_text())
    assert [r["status"] for r in report["person_steps"]] == ["skipped"] * 3 + ["ok"] * 4   # not ok first
    page = (root / "out" / "report.html").read_text()
    assert '<a href="anna/animation.glb">' in page and "nothing to animate" in page
    assert not list((root / "out").rglob(".facereg-tmp-*"))


def test_rerun_skips_unchanged_steps_redoes_changed_and_force(stepped):
    root, result, _ = stepped
    out = root / "out"
    before = {p: p.read_bytes() for p in out.glob("*/*.glb")}
    again = run_batch(root / "scans", out, levels=LEVELS, workers=1, processes=False, write_obj=False,
                      animate=True, transfer_from="anna")
    assert again.done == [] and again.steps_done == [] and again.steps_skipped == ["anna/animate", "bert/animate", "bert/transfer_from_anna",
                                                         "cleo/transfer_from_anna"]
    assert {p: p.read_bytes() for p in out.glob("*/*.glb")} == before
    # bert's smile changes: bert's animation is redone; the transfer onto bert reads only bert's neutral
    write_landmarks(root / "scans" / "bert" / "smile.landmarks.json", expression_landmarks(5.0))
    changed = run_batch(root / "scans", out, levels=LEVELS, workers=1, processes=False, write_obj=False,
                        animate=True, transfer_from="anna")
    assert changed.done == ["bert/smile"]
    assert [k for k in changed.steps_done if k in changed.steps_skipped] == []
    assert "bert/animate" in changed.steps_done and "bert/transfer_from_anna" in changed.steps_skipped
    assert (out / "bert" / "animation.glb").read_bytes() != before[out / "bert" / "animation.glb"]
    # another method is another step: redone
    scaled = run_batch(root / "scans", out, levels=LEVELS, workers=1, processes=False, write_obj=False,
                       animate=True, transfer_from="anna", transfer_method="scaled")
    assert scaled.steps_skipped == ["anna/animate", "bert/animate"]
    assert steps_by_key(scaled)["cleo/transfer_from_anna"]["method"] == "scaled"
    forced = run_batch(root / "scans", out, levels=LEVELS, workers=1, processes=False, write_obj=False,
                       animate=True, transfer_from="anna", transfer_method="scaled", force=True)
    assert forced.steps_skipped == [] and len(forced.steps_done) == 4     # the 3 that cannot run: recorded
    # a run without the options keeps the GLBs that are still current, drops those that are not
    plain = run_batch(root / "scans", out, levels=LEVELS, workers=1, processes=False, write_obj=False)
    assert sorted(steps_by_key(plain)) == ["anna/animate", "bert/animate", "bert/transfer_from_anna",
                                           "cleo/transfer_from_anna"]
    write_landmarks(root / "scans" / "bert" / "smile.landmarks.json", expression_landmarks(1.0))
    dropped = run_batch(root / "scans", out, levels=LEVELS, workers=1, processes=False, write_obj=False)
    assert "bert/animate" not in steps_by_key(dropped) and not (out / "bert" / "animation.glb").exists()
    assert (out / "anna" / "animation.glb").is_file()


def test_a_failing_step_is_recorded_and_the_others_go_on(tmp_path, monkeypatch):
    import facereg.animation as animation

    make_people(tmp_path / "scans")
    real = animation.animate_person

    def animate_person(dataset, person, **options):
        if person == "anna":
            raise DatasetError("anna: made to fail by the test")
        return real(dataset, person, **options)

    monkeypatch.setattr(animation, "animate_person", animate_person)
    result = run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, workers=1, processes=False,
                       write_obj=False, animate=True)
    steps = steps_by_key(result)
    assert steps["anna/animate"]["status"] == "failed"
    assert steps["anna/animate"]["reason"] == "anna: made to fail by the test"
    assert steps["bert/animate"]["status"] == "ok" and (tmp_path / "out" / "bert" / "animation.glb").is_file()
    assert not (tmp_path / "out" / "anna" / "animation.glb").exists()


def test_unknown_transfer_from_is_refused_before_any_work(tmp_path):
    from typer.testing import CliRunner

    from facereg.cli import app

    make_people(tmp_path / "scans")
    failed = CliRunner().invoke(app, ["batch", str(tmp_path / "scans"), "--out", str(tmp_path / "out"),
                                      "--transfer-from", "zed", "--levels", str(LEVELS)])
    assert failed.exit_code == 2
    assert failed.stderr == (f"error: {tmp_path / 'scans'}: --transfer-from 'zed' is not a person of the input; "
                             "use one of anna, bert, cleo, dora\n")
    assert not (tmp_path / "out").exists()


def test_the_glbs_are_those_of_the_animate_and_transfer_commands(tmp_path):
    from typer.testing import CliRunner

    from facereg.cli import app

    make_people(tmp_path / "scans")
    out = tmp_path / "out"
    run_batch(tmp_path / "scans", out, levels=LEVELS, workers=1, processes=False, write_obj=False,
              animate=True, transfer_from="anna", transfer_method="scaled")
    runner = CliRunner()
    animated = runner.invoke(app, ["animate", "bert", "--dataset", str(out), "-o", str(tmp_path / "a.glb")])
    assert animated.exit_code == 0, animated.output
    assert (tmp_path / "a.glb").read_bytes() == (out / "bert" / "animation.glb").read_bytes()
    moved = runner.invoke(app, ["transfer", "--dataset", str(out), "--source-person", "anna", "--target-person",
                                "cleo", "--method", "scaled", "-o", str(tmp_path / "t.glb")])
    assert moved.exit_code == 0, moved.output
    assert (tmp_path / "t.glb").read_bytes() == (out / "cleo" / "transfer_from_anna.glb").read_bytes()
