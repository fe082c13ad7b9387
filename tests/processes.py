"""Run the CLI as a subprocess, kill it, and inspect what it leaves (for the interruption tests)."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import facereg

SRC = str(Path(facereg.__file__).resolve().parents[1])
RUNNER = "import sys; sys.argv[0] = 'facereg'; from facereg.cli import app; app()"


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
    return [str(p.relative_to(folder)) for p in folder.rglob(".facereg-tmp-*")]
