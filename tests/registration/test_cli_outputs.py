"""The output rule through the command line: inputs never overwritten, other kinds of folders never
written into, existing files replaced only when they are the command's own (else exit 2 naming
--overwrite)."""

from __future__ import annotations

import hashlib
import json
import os

import pytest
from typer.testing import CliRunner

from facereg.cli import app

from test_dataset import make_plane_dataset  # noqa: E402  (same folder)

runner = CliRunner()


def tree(root) -> dict[str, str]:
    """Every file below `root` with its SHA-1 (byte-for-byte comparisons)."""
    return {str(p.relative_to(root)): hashlib.sha1(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture()
def registered(tmp_path):
    make_plane_dataset(tmp_path / "scans", {"s00": 0.0, "s01": 1.0})
    result = runner.invoke(app, ["register-dataset", str(tmp_path / "scans"), "--out", str(tmp_path / "reg"),
                                 "--levels", "1", "--workers", "1"])
    assert result.exit_code == 0, result.output
    return tmp_path / "scans", tmp_path / "reg"


def test_register_never_writes_over_its_inputs(tmp_path, scan):
    mesh, landmarks = scan
    before = tree(tmp_path)
    link = tmp_path / "link.obj"
    link.symlink_to(mesh)
    # other.png is the input's texture under another name: other.obj's texture would overwrite it.
    (mesh.parent / "other.png").symlink_to(mesh.with_suffix(".png"))
    for out in (mesh, link):
        result = runner.invoke(app, ["register", str(mesh), str(landmarks), "-o", str(out), "--levels", "1",
                                     "--overwrite"])
        assert result.exit_code == 2, result.output
        assert result.stderr == (f"error: {out}: is an input of this command or a file an input uses; write the "
                                 "output elsewhere\n")
    result = runner.invoke(app, ["register", str(mesh), str(landmarks), "-o", str(mesh.parent / "other.obj"),
                                 "--levels", "1", "--overwrite"])
    assert result.exit_code == 2, result.output
    assert result.stderr.startswith(f"error: {mesh.parent / 'other.png'}: would overwrite {mesh.with_suffix('.png')}")
    link.unlink()
    (mesh.parent / "other.png").unlink()
    assert tree(tmp_path) == before


def test_register_replaces_its_own_output_and_needs_overwrite_for_others(tmp_path, scan):
    mesh, landmarks = scan
    out = tmp_path / "out" / "reg.obj"
    argv = ["register", str(mesh), str(landmarks), "-o", str(out), "--levels", "1"]
    assert runner.invoke(app, argv).exit_code == 0
    first = tree(out.parent)
    assert sorted(first) == [".facereg-output.json", "reg.mtl", "reg.obj", "reg.png", "reg.reg.npz"]
    result = runner.invoke(app, argv)   # its own earlier output: replaced, same bytes
    assert result.exit_code == 0, result.output
    assert tree(out.parent) == first
    user = tmp_path / "out" / "mine.obj"
    user.write_text("# somebody's mesh\n")
    result = runner.invoke(app, argv[:-4] + ["-o", str(user), "--levels", "1"])
    assert result.exit_code == 2
    assert result.stderr == (f"error: {user}: exists and was not written by `facereg register`; pass --overwrite "
                             "to replace it, or choose another path\n")
    assert user.read_text() == "# somebody's mesh\n"
    assert runner.invoke(app, argv[:-4] + ["-o", str(user), "--levels", "1", "--overwrite"]).exit_code == 0
    assert user.read_text() != "# somebody's mesh\n"


def test_register_dataset_into_its_input_is_refused(registered):
    scans, reg = registered
    before = tree(scans)
    for out in (scans, scans.parent, scans / "s00"):
        result = runner.invoke(app, ["register-dataset", str(scans), "--out", str(out), "--levels", "1",
                                     "--overwrite"])
        assert result.exit_code == 2, (out, result.output)
        assert result.stderr.count("\n") == 1 and result.stderr.startswith(f"error: {out}: ")
    assert tree(scans) == before
    # Its own earlier output is redone in place.
    again = runner.invoke(app, ["register-dataset", str(scans), "--out", str(reg), "--levels", "2", "--workers", "1"])
    assert again.exit_code == 0, again.output
    manifest = json.loads((reg / "manifest.json").read_text())
    assert manifest["levels"] == 2 and not [p for p in os.listdir(reg.parent) if p.startswith(".facereg-tmp")]


def test_transfer_animate_caricature_never_write_into_a_registered_dataset(registered):
    scans, reg = registered
    before = tree(reg)
    cases = [["transfer", "--dataset", str(reg), "--source-person", "s00", "--target-person", "s01",
              "-o", str(reg / "s00")],
             ["animate", "s00", "--dataset", str(reg), "-o", str(reg / "s00" / "a.glb")],
             ["caricature", "--dataset", str(reg), "--person", "s00", "-o", str(reg / "s00" / "neutral.obj")],
             ["evaluate", "transfer", str(reg), "-o", str(reg / "manifest.json")],
             ["register", str(scans / "s00" / "neutral.obj"), str(scans / "s00" / "neutral.landmarks.json"),
              "-o", str(reg / "s00" / "neutral.obj"), "--levels", "1", "--overwrite"]]
    for argv in cases:
        result = runner.invoke(app, argv)
        assert result.exit_code == 2, (argv, result.output)
        assert result.stderr.count("\n") == 1 and "inside" in result.stderr, result.stderr
    assert tree(reg) == before


def test_synth_never_replaces_another_kind_of_folder(tmp_path, registered):
    scans, reg = registered
    before = tree(reg)
    result = runner.invoke(app, ["data", "synth", "--out", str(reg), "--subjects", "1", "--no-progress",
                                 "--overwrite"])
    assert result.exit_code == 2
    assert result.stderr == (f"error: {reg}: is an output folder of `facereg batch`, not of "
                             "`facereg data synth`; give a new or empty folder\n")
    assert tree(reg) == before


def test_landmark_never_writes_over_the_model_landmarks(scan):
    mesh, landmarks = scan
    before = landmarks.read_bytes()
    result = runner.invoke(app, ["landmark", str(mesh), "--model", str(mesh), "--model-landmarks", str(landmarks),
                                 "-o", str(landmarks), "--overwrite"])
    assert result.exit_code == 2 and "an input of this command" in result.stderr
    assert landmarks.read_bytes() == before


def test_consumers_refuse_registrations_of_two_runs(tmp_path, registered):
    import numpy as np

    _, reg = registered
    np.save(reg / "s01" / "neutral.npy", np.zeros((17, 3)))   # as left by a run with other --levels
    result = runner.invoke(app, ["animate", "s01", "--dataset", str(reg), "-o", str(tmp_path / "a.glb")])
    assert result.exit_code == 2, result.output
    assert result.stderr.startswith(f"error: {reg}: s01/neutral.npy has (17, 3) vertices but topology.npz")
    assert not (tmp_path / "a.glb").exists()
