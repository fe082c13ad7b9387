"""`facereg batch --scheduler` on a cluster the user started: `dask scheduler` and two `dask worker`
processes on 127.0.0.1; one worker is killed mid-run and the batch still finishes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("distributed")

from processes import SRC  # noqa: E402
from test_batch import LEVELS, make_study, outputs  # noqa: E402  (same folder)

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not sys.platform.startswith("linux"), reason="uses SIGKILL")]
DASK = str(Path(sys.executable).with_name("dask"))


def _start(*argv, env, log):
    return subprocess.Popen([DASK, *argv], env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)


@pytest.fixture()
def cluster(tmp_path):
    """A scheduler and two workers (no nanny: one process each), slowed to 1 s more per scan."""
    if not os.path.exists(DASK):
        pytest.skip(f"no `dask` command beside {sys.executable}")
    env = dict(os.environ, PYTHONPATH=SRC, FACEREG_TEST_BATCH_DELAY="1")
    log = open(tmp_path / "dask.log", "wb")
    scheduler_file = tmp_path / "scheduler.json"
    processes = [_start("scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address", "127.0.0.1:0",
                        "--scheduler-file", str(scheduler_file), env=env, log=log)]
    try:
        deadline = time.monotonic() + 120
        while not scheduler_file.is_file() and time.monotonic() < deadline:
            time.sleep(0.1)
        address = json.loads(scheduler_file.read_text())["address"]
        for name in ("w1", "w2"):
            processes.append(_start("worker", "--scheduler-file", str(scheduler_file), "--host", "127.0.0.1",
                                    "--nthreads", "1", "--no-nanny", "--name", name, "--memory-limit", "0",
                                    "--no-dashboard", env=env, log=log))
        from distributed import Client

        with Client(address, timeout="60s") as client:
            client.wait_for_workers(2, timeout=120)
        yield address, processes[1:]
    finally:
        for process in reversed(processes):
            if process.poll() is None:
                os.killpg(process.pid, signal.SIGKILL)
            process.wait(timeout=30)
        log.close()


def test_batch_through_a_user_cluster_survives_a_killed_worker(tmp_path, cluster):
    from facereg.datasets.batch import run_batch

    address, workers = cluster
    make_study(tmp_path / "scans", corrupt=False)
    killed = []

    def kill_one(record, done, total):
        if not killed:             # after the first scan: one worker dies with whatever it runs
            os.killpg(workers[0].pid, signal.SIGKILL)
            killed.append(workers[0].wait(timeout=30))

    result = run_batch(tmp_path / "scans", tmp_path / "out", levels=LEVELS, scheduler=address, on_record=kill_one)
    assert killed == [-signal.SIGKILL]
    assert [r["status"] for r in result.records] == ["ok"] * 3, result.records
    assert workers[1].poll() is None       # the user's cluster is left running
    # the same outputs as a run of its own (in this process)
    whole = run_batch(tmp_path / "scans", tmp_path / "whole", levels=LEVELS, workers=1, processes=False)
    assert [r["status"] for r in whole.records] == ["ok"] * 3
    assert outputs(tmp_path / "out") == outputs(tmp_path / "whole")
    assert np.isfinite([r["time_s"] for r in result.records]).all()
