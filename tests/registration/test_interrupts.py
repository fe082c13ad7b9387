"""SIGKILL in the middle of `register` and `register-dataset`: the old set or the new set, never a mix;
no worker outlives its parent; the re-run cleans up and gives the bytes of an uninterrupted run."""

from __future__ import annotations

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


def test_killed_register_dataset_leaves_no_workers_and_reruns(tmp_path):
    make_plane_dataset(tmp_path / "scans", {f"s{i:02d}": 0.3 * i for i in range(4)})
    argv = ("register-dataset", tmp_path / "scans", "--out", tmp_path / "reg", "--levels", "2", "--workers", "2")
    process = start(*argv)
    stage = wait_until(lambda: [p for p in tmp_path.glob(".facereg-tmp-*") if any(p.glob("s0*"))])
    workers = wait_until(lambda: descendants(process.pid))
    kill(process)
    wait_until(lambda: not any(alive(pid) for pid in workers), timeout=10)
    assert stage and not (tmp_path / "reg").exists()   # no half dataset in place
    run(*argv)
    assert temporaries(tmp_path) == []
    run("register-dataset", tmp_path / "scans", "--out", tmp_path / "clean", "--levels", "2", "--workers", "1")
    assert tree(tmp_path / "reg", skip_times=True) == tree(tmp_path / "clean", skip_times=True)
    # Killed just before the swap over the previous dataset: the previous one stays whole.
    previous = tree(tmp_path / "reg")
    process = start(*argv[:-4], "--levels", "1", "--workers", "1", pause=60)
    wait_until(lambda: "staged" in process.stderr.readline())
    kill(process)
    assert tree(tmp_path / "reg") == previous


def test_sigterm_stops_workers_and_removes_the_staged_folder(tmp_path):
    import signal

    make_plane_dataset(tmp_path / "scans", {f"s{i:02d}": 0.3 * i for i in range(4)})
    process = start("register-dataset", tmp_path / "scans", "--out", tmp_path / "reg", "--levels", "2",
                    "--workers", "2")
    wait_until(lambda: [p for p in tmp_path.glob(".facereg-tmp-*") if any(p.glob("s0*"))])
    workers = wait_until(lambda: descendants(process.pid))
    process.send_signal(signal.SIGTERM)
    assert process.wait(timeout=60) == 130
    process.stderr.close()
    wait_until(lambda: not any(alive(pid) for pid in workers), timeout=10)
    assert temporaries(tmp_path) == [] and not (tmp_path / "reg").exists()
