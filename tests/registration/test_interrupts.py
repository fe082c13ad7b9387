"""SIGKILL in the middle of `register` and `register-dataset`: the old set or the new set, never a mix;
no worker outlives its parent; the re-run cleans up and gives the bytes of an uninterrupted run."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import facereg
from facereg.io import save_mesh
from facereg.io.landmarks import write_landmarks
from facereg.registration import load_base

from test_dataset import make_plane_dataset  # noqa: E402  (same folder)
from test_subdivide import layout_landmarks, on_plane, plane_mesh  # noqa: E402

SRC = str(Path(facereg.__file__).resolve().parents[1])
RUNNER = "import sys; sys.argv[0] = 'facereg'; from facereg.cli import app; app()"
pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc and SIGKILL")


def start(*argv, pause: float | None = None) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=SRC)
    if pause is not None:
        env["FACEREG_TEST_PAUSE_BEFORE_COMMIT"] = str(pause)
    return subprocess.Popen([sys.executable, "-c", RUNNER, *map(str, argv)], env=env, stderr=subprocess.PIPE,
                            stdout=subprocess.DEVNULL, text=True)


def run(*argv) -> None:
    process = start(*argv)
    _, stderr = process.communicate(timeout=600)
    assert process.returncode == 0, stderr


def descendants(pid: int) -> set[int]:
    """Every process below `pid` (from /proc/<pid>/task/*/children)."""
    found, todo = set(), [pid]
    while todo:
        current = todo.pop()
        for task in Path(f"/proc/{current}/task").glob("*"):
            try:
                children = [int(c) for c in (task / "children").read_text().split()]
            except OSError:
                continue
            todo += [c for c in children if c not in found]
            found.update(children)
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def wait_until(condition, timeout: float = 300.0, step: float = 0.02):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(step)
    raise AssertionError("timed out")


def kill(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    process.stderr.close()


def tree(root: Path, *, skip_times: bool = False) -> dict[str, str]:
    """SHA-1 of every committed file below `root`."""
    files = {}
    for path in sorted(root.rglob("*")):
        if not path.is_file() or any(part.startswith(".facereg-tmp-") for part in path.relative_to(root).parts):
            continue   # a killed run's leftovers: not part of either set (the next run removes them)
        data = path.read_bytes()
        if skip_times and path.name == "manifest.json":
            manifest = json.loads(data)
            for record in manifest.get("scans", []):
                record.pop("time_s", None)
                record.pop("landmark_time_s", None)
            data = json.dumps(manifest, sort_keys=True).encode()
        files[str(path.relative_to(root))] = hashlib.sha1(data).hexdigest()
    return files


def temporaries(folder: Path) -> list[str]:
    return [p.name for p in folder.rglob(".facereg-tmp-*")]


@pytest.fixture()
def scan(tmp_path):
    folder = tmp_path / "in"
    folder.mkdir()
    save_mesh(folder / "plane.obj", plane_mesh())
    write_landmarks(folder / "plane.landmarks.json", layout_landmarks(load_base("ibug68"), on_plane))
    return folder / "plane.obj", folder / "plane.landmarks.json"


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
