"""SIGKILL in the middle of `register`: the old set or the new set, never a mix; of `register-dataset`
(`batch`): the scans committed so far; no worker outlives its parent; the re-run cleans up and gives
the bytes of an uninterrupted run."""

from __future__ import annotations

import json
import sys
import time

import pytest

from test_dataset import make_plane_dataset  # noqa: E402  (same folder)
from processes import alive, descendants, kill, run, start, temporaries, tree, wait_until

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc and SIGKILL")


def test_killed_register_leaves_the_old_set_and_the_rerun_cleans_up(tmp_path, scan):
    mesh, landmarks = scan
    out = tmp_path / "out"
    run("register", mesh, landmarks, "-o", out / "face.obj", "--levels", "1")
    old = tree(out)
    # Killed with the new set (other levels) written but not committed.
    process = start("register", mesh, landmarks, "-o", out / "face.obj", "--levels", "2", pause=60)
    wait_until(lambda: "staged" in process.stderr.readline())
    assert temporaries(out)
    kill(process)
    assert tree(out) == old
    # Killed early (before anything is staged).
    process = start("register", mesh, landmarks, "-o", out / "face.obj", "--levels", "2")
    time.sleep(0.3)
    kill(process)
    assert tree(out) == old
    # The re-run removes the leftovers and gives the bytes of an uninterrupted run.
    run("register", mesh, landmarks, "-o", out / "face.obj", "--levels", "2")
    assert temporaries(out) == []
    run("register", mesh, landmarks, "-o", tmp_path / "clean" / "face.obj", "--levels", "2")
    assert tree(out) == tree(tmp_path / "clean")


def _committed(folder) -> list[str]:
    """The scans the manifest of a batch output lists as done (none while it is not written yet)."""
    try:
        return [f"{r['subject']}/{r['expression']}" for r in json.loads((folder / "manifest.json").read_text())["scans"]]
    except (OSError, ValueError, KeyError):
        return []


def _registered_files(folder) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.suffix in (".npy", ".obj", ".npz") and ".facereg-tmp-" not in str(p)}


def test_killed_register_dataset_leaves_no_workers_and_reruns(tmp_path):
    # register-dataset is `batch`: scans are committed one by one, and a re-run does the rest.
    make_plane_dataset(tmp_path / "scans", {f"s{i:02d}": 0.3 * i for i in range(4)})
    argv = ("register-dataset", tmp_path / "scans", "--out", tmp_path / "reg", "--levels", "2", "--workers", "2")
    process = start(*argv)
    wait_until(lambda: _committed(tmp_path / "reg"))
    workers = descendants(process.pid)
    kill(process)
    wait_until(lambda: not any(alive(pid) for pid in workers), timeout=10)
    done = _committed(tmp_path / "reg")
    assert done and all((tmp_path / "reg" / f"{key}.npy").is_file() for key in done)
    run(*argv)
    assert temporaries(tmp_path) == [] and len(_committed(tmp_path / "reg")) == 4
    run("register-dataset", tmp_path / "scans", "--out", tmp_path / "clean", "--levels", "2", "--workers", "1")
    assert _registered_files(tmp_path / "reg") == _registered_files(tmp_path / "clean")


def test_sigterm_stops_workers_and_keeps_the_finished_scans(tmp_path, monkeypatch):
    import signal

    monkeypatch.setenv("FACEREG_TEST_BATCH_DELAY", "2")     # each scan takes 2 s more: stopped mid-way
    make_plane_dataset(tmp_path / "scans", {f"s{i:02d}": 0.3 * i for i in range(4)})
    process = start("register-dataset", tmp_path / "scans", "--out", tmp_path / "reg", "--levels", "2",
                    "--workers", "2")
    wait_until(lambda: _committed(tmp_path / "reg"))
    workers = descendants(process.pid)
    process.send_signal(signal.SIGTERM)
    said = process.stderr.read()
    assert process.wait(timeout=60) == 130, said
    assert said.strip().splitlines()[-1].endswith("run the same command again to resume"), said
    process.stderr.close()
    wait_until(lambda: not any(alive(pid) for pid in workers), timeout=10)
    assert temporaries(tmp_path) == [] and _committed(tmp_path / "reg")
