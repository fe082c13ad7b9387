"""The output rule (facereg.io.outputs): what a command may write, and whole-set commits."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from facereg.io.atomic import TEMP_PREFIX
from facereg.io.outputs import MARKER, OutputError, claim_output, clean_stale, staged_output


def _dead_pid() -> int:
    process = subprocess.Popen([sys.executable, "-c", "pass"])
    process.wait()
    return process.pid


def _write_set(target, files: dict[str, bytes]) -> None:
    with staged_output(target) as staged:
        for name, data in files.items():
            (staged.parent / name).write_bytes(data)


def test_a_file_set_is_committed_whole_and_marked(tmp_path):
    target = claim_output(tmp_path / "face.obj", command="register")
    _write_set(target, {"face.obj": b"obj", "face.mtl": b"mtl", "face.png": b"png"})
    assert sorted(os.listdir(tmp_path)) == [MARKER, "face.mtl", "face.obj", "face.png"]
    marker = json.loads((tmp_path / MARKER).read_text())
    assert marker["outputs"]["face.obj"] == {"command": "register", "files": ["face.mtl", "face.obj", "face.png"]}
    # Its own earlier output is replaced without --overwrite; a file of the old set not in the new one goes.
    _write_set(claim_output(tmp_path / "face.obj", command="register"), {"face.obj": b"obj2", "face.mtl": b"m2"})
    assert sorted(os.listdir(tmp_path)) == [MARKER, "face.mtl", "face.obj"]
    assert (tmp_path / "face.obj").read_bytes() == b"obj2"


def test_an_error_while_writing_leaves_the_old_set_and_no_temp(tmp_path):
    _write_set(claim_output(tmp_path / "face.obj", command="register"), {"face.obj": b"old", "face.png": b"old"})
    with pytest.raises(RuntimeError):
        with staged_output(claim_output(tmp_path / "face.obj", command="register")) as staged:
            staged.write_bytes(b"new")
            raise RuntimeError("writer failed")
    assert sorted(os.listdir(tmp_path)) == [MARKER, "face.obj", "face.png"]
    assert (tmp_path / "face.obj").read_bytes() == b"old"


def test_existing_files_of_others_need_overwrite(tmp_path):
    (tmp_path / "face.obj").write_bytes(b"the user's")
    with pytest.raises(OutputError, match="exists and was not written by `facereg register`; pass --overwrite"):
        claim_output(tmp_path / "face.obj", command="register")
    # Another command's output is not this command's either.
    _write_set(claim_output(tmp_path / "a.glb", command="animate"), {"a.glb": b"glb"})
    with pytest.raises(OutputError, match="--overwrite"):
        claim_output(tmp_path / "a.glb", command="caricature")
    _write_set(claim_output(tmp_path / "face.obj", command="register", overwrite=True), {"face.obj": b"ours"})
    assert (tmp_path / "face.obj").read_bytes() == b"ours"
    # A companion that belongs to somebody else is refused at commit, nothing replaced.
    (tmp_path / "b.png").write_bytes(b"photo")
    target = claim_output(tmp_path / "b.obj", command="register")
    with pytest.raises(OutputError, match="b.png: exists and was not written"):
        _write_set(target, {"b.obj": b"obj", "b.png": b"texture"})
    assert (tmp_path / "b.png").read_bytes() == b"photo" and not (tmp_path / "b.obj").exists()


def test_inputs_are_never_outputs_by_identity(tmp_path):
    scan = tmp_path / "scan.obj"
    scan.write_bytes(b"v 0 0 0\n")
    (tmp_path / "scan.png").write_bytes(b"texture")
    (tmp_path / "link.obj").symlink_to(scan)
    os.link(scan, tmp_path / "hard.obj")
    for path in (scan, tmp_path / "link.obj", tmp_path / "hard.obj", tmp_path / "scan.png"):
        with pytest.raises(OutputError, match="is an input of this command"):
            claim_output(path, command="register", inputs=[scan], overwrite=True)
    (tmp_path / "scan.mtl").write_text("newmtl m\nmap_Kd photo.jpg\n")
    (tmp_path / "photo.jpg").write_bytes(b"jpeg")
    with pytest.raises(OutputError, match="is an input"):
        claim_output(tmp_path / "photo.jpg", command="render", inputs=[scan], overwrite=True)


def test_folders_inputs_and_other_kinds(tmp_path):
    data = tmp_path / "db"
    data.mkdir()
    (data / "manifest.json").write_text(json.dumps({"format": "facereg.synthetic-scans"}))
    with pytest.raises(OutputError, match="is inside the input folder"):
        claim_output(data, command="register-dataset", datasets=[data], folder=True, overwrite=True)
    with pytest.raises(OutputError, match="holds an input"):
        claim_output(tmp_path, command="register-dataset", datasets=[data], folder=True, overwrite=True)
    with pytest.raises(OutputError, match="is an output folder of `facereg data synth`"):
        claim_output(data, command="register-dataset", folder=True, overwrite=True)
    with pytest.raises(OutputError, match="is inside .*db, an output folder of `facereg data synth`"):
        claim_output(data / "s00" / "x.glb", command="animate", overwrite=True)
    claim_output(data, command="data synth", folder=True)   # its own (earlier, unmarked) dataset
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("x")
    with pytest.raises(OutputError, match="is not an earlier output of `facereg data synth`; give a new or empty"):
        claim_output(tmp_path / "mine", command="data synth", folder=True, overwrite=True)
    with pytest.raises(OutputError, match="is a folder; give a file path"):
        claim_output(tmp_path / "mine", command="render", overwrite=True)


def test_a_folder_is_swapped_in_whole(tmp_path):
    out = tmp_path / "reg"
    for generation in (b"1", b"2"):
        with staged_output(claim_output(out, command="register-dataset", folder=True)) as stage:
            (stage / "s00").mkdir()
            (stage / "s00" / "neutral.npy").write_bytes(generation)
            (stage / "manifest.json").write_text("{}")
        assert (out / "s00" / "neutral.npy").read_bytes() == generation
        assert json.loads((out / MARKER).read_text())["command"] == "register-dataset"
    assert sorted(os.listdir(tmp_path)) == ["reg"]
    with pytest.raises(KeyboardInterrupt):
        with staged_output(claim_output(out, command="register-dataset", folder=True)) as stage:
            (stage / "half").write_bytes(b"x")
            raise KeyboardInterrupt
    assert sorted(os.listdir(tmp_path)) == ["reg"] and (out / "s00" / "neutral.npy").read_bytes() == b"2"


def test_stale_leftovers_are_removed_and_an_interrupted_commit_finished(tmp_path):
    pid = _dead_pid()
    (tmp_path / f"{TEMP_PREFIX}{pid}-face.abc.png").write_bytes(b"half a png")
    (tmp_path / f"{TEMP_PREFIX}{pid}-xyz-reg").mkdir()
    live = tmp_path / f"{TEMP_PREFIX}{os.getpid()}-busy"
    live.mkdir()
    # A commit killed after its journal: the staged files are moved in and the marker written.
    stage = tmp_path / f"{TEMP_PREFIX}{pid}-abc-face.obj"
    stage.mkdir()
    (stage / "face.obj").write_bytes(b"new obj")
    (tmp_path / "face.png").write_bytes(b"new png")   # moved before the kill
    (stage / ".facereg-commit.json").write_text(json.dumps(
        {"moves": ["face.obj", "face.png"], "remove": [], "main": "face.obj", "command": "register"}))
    clean_stale(tmp_path)
    assert sorted(os.listdir(tmp_path)) == sorted([MARKER, "face.obj", "face.png", live.name])
    assert (tmp_path / "face.obj").read_bytes() == b"new obj"
    claim_output(tmp_path / "face.obj", command="register")   # recorded as its own output
