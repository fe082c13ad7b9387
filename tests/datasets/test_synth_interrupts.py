"""SIGKILL of `facereg data synth` with worker processes: no orphaned workers, the previous dataset
(or none) in place, and a re-run into the same folder gives the bytes of an uninterrupted run."""

from __future__ import annotations

import sys

import pytest

from processes import alive, descendants, kill, run, start, temporaries, tree, wait_until

pytestmark = [pytest.mark.shared_data,
              pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses /proc and SIGKILL")]
SMALL = ("--subjects", "2", "--width", "48", "--height", "56", "--expressions", "neutral,joy", "--no-progress")


def test_killed_synth_leaves_no_workers_and_reruns_to_the_same_bytes(tmp_path, ict_archive):
    argv = ("data", "synth", "--out", tmp_path / "db", *SMALL, "--workers", "2")
    process = start(*argv)
    # Kill once its staged folder exists and the pool's workers (forkserver children) are up.
    wait_until(lambda: list(tmp_path.glob(".facereg-tmp-*")))
    workers = wait_until(lambda: (lambda found: found if len(found) >= 3 else None)(descendants(process.pid)))
    kill(process)
    wait_until(lambda: not any(alive(pid) for pid in workers), timeout=15)
    assert not (tmp_path / "db").exists()
    run(*argv)   # the same folder again: no "not an earlier synthetic dataset" refusal
    assert temporaries(tmp_path) == []
    run("data", "synth", "--out", tmp_path / "clean", *SMALL, "--workers", "1")
    assert tree(tmp_path / "db") == tree(tmp_path / "clean")
    # Killed before the swap over the previous dataset: that one stays whole.
    previous = tree(tmp_path / "db")
    process = start("data", "synth", "--out", tmp_path / "db", *SMALL, "--workers", "1", "--seed", "3", pause=60)
    wait_until(lambda: "staged" in process.stderr.readline())
    kill(process)
    assert tree(tmp_path / "db") == previous
