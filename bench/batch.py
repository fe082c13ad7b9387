"""`facereg batch` throughput on Dask: scans per minute with 1 and 2 local workers, and the engine's
overhead against calling the same per-scan function directly in one process.

Data: 5 synthetic people x 7 expressions (35 scans, 120 x 140 range images, ground-truth landmarks
beside each scan), made once in the cache (needs ICT-FaceKit: ../shared or `facereg data ict`). Runs,
each into a fresh output folder, levels 4, textured OBJ and the two report thumbnails written:

* ``direct``: :func:`facereg.datasets.batch.process_scan` called for every scan in this process: the
  same steps and per-scan files as a batch (load, landmarks, registration, OBJ + texture, flags,
  landmarks used, thumbnails), no Dask, no input hashing, no manifest or report;
* ``batch_1_worker`` / ``batch_2_workers``: :func:`facereg.datasets.batch.run_batch` with a
  LocalCluster of 1 / 2 worker processes, wall time including the cluster's start and stop, the
  input hashing and the manifest (after every scan) and report;
* ``direct`` runs twice, before and after ``batch_1_worker`` (A-B-A), each in a new process (cold,
  like a batch worker: a second loop in a warm process was 10-15 % cheaper in CPU): the overhead
  compares the batch with the mean of the two, which cancels a load that drifts steadily;
* with ``--dask-env``, also ``batch_1_worker_dask_env``: the 1-worker run with Dask's own worker
  environment (``MALLOC_TRIM_THRESHOLD_=65536``, one BLAS/OpenMP thread) instead of
  :func:`facereg.datasets.batch.worker_environ`.

overhead = batch_1_worker / direct - 1 (goal of issue 13: <= 5 %), in wall time and in CPU time (user
+ sys of this process and of the worker processes it started; much less sensitive to other jobs on
the machine than wall time); and the share of the 1-worker run's wall time spent outside the scans
themselves (wall - sum of the per-scan times its records give). The 1-minute load average is
recorded at the start and end of every run. The machine is shared: figures are noisy. Writes
bench/results/batch.json.

    PYTHONPATH=src .venv/bin/python bench/batch.py [--dask-env]
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

from facereg.datasets.batch import find_scans, process_scan, run_batch
from facereg.paths import cache_dir
from facereg.registration.base import load_base

LEVELS = 4


def dataset() -> Path:
    root = cache_dir() / "bench" / "synth_batch"
    if not (root / "manifest.json").is_file():
        from facereg.datasets.synth import synthesize_dataset

        synthesize_dataset(root, subjects=5, seed=11, width=120, height=140, workers=2, progress=False,
                           preview=False)
    return root


def _cpu_s() -> float:
    """User + sys CPU seconds of this process and of its children that have ended (the workers)."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


class Run:
    """Wall and CPU time and the load average of one run."""

    def __enter__(self):
        self.load = [os.getloadavg()[0]]
        self.cpu, self.started = _cpu_s(), time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.wall = time.perf_counter() - self.started
        self.cpu = _cpu_s() - self.cpu
        self.load.append(os.getloadavg()[0])


def direct_in_fresh_process(root: Path, out: Path) -> tuple[Run, float]:
    """:func:`direct` in a new Python process: cold like a batch worker (lazy imports, in-memory
    caches of the topology and layouts), whichever run came before. Its wall and CPU time are measured
    in it, around the loop (after the imports this script makes at its top, as in this process)."""
    import subprocess

    said = subprocess.run([sys.executable, __file__, "--direct", str(root), str(out)], capture_output=True,
                          text=True, check=True).stdout
    figures = json.loads(said.strip().splitlines()[-1])
    run = Run()
    run.wall, run.cpu, run.load = figures["wall"], figures["cpu"], figures["load"]
    return run, figures["work"]


def direct(root: Path, out: Path) -> tuple[Run, float]:
    base = load_base("ibug68")
    scans = find_scans(root)
    work = 0.0
    with Run() as run:
        for scan in scans:
            record = process_scan({"person": scan.person, "expression": scan.expression, "mesh": str(scan.mesh),
                                   "landmarks": str(scan.landmarks), "unit": None, "model": None,
                                   "model_landmarks": None, "model_unit": None, "base": base, "levels": LEVELS,
                                   "write_obj": True, "out": str(out), "hash": ""})
            assert record["status"] == "ok", record
            work += record["time_s"]
    return run, work


def dask_environ(workers: int) -> dict:
    return {"MALLOC_TRIM_THRESHOLD_": 65536, "OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1}


def batch(root: Path, out: Path, workers: int, *, environ=None) -> tuple[Run, float]:
    import facereg.datasets.batch as engine

    ours = engine.worker_environ
    engine.worker_environ = environ or ours
    try:
        with Run() as run:
            result = run_batch(root, out, levels=LEVELS, workers=workers)
    finally:
        engine.worker_environ = ours
    assert not result.failed, result.failed[:1]
    return run, sum(r["time_s"] for r in result.records)


def main() -> None:
    root = dataset()
    count = len(find_scans(root))
    work = Path(tempfile.mkdtemp(prefix="facereg-bench-batch-"))
    runs = {}
    try:
        runs["direct"] = direct_in_fresh_process(root, work / "direct")
        runs["batch_1_worker"] = batch(root, work / "b1", 1)
        runs["direct_again"] = direct_in_fresh_process(root, work / "direct2")
        runs["batch_2_workers"] = batch(root, work / "b2", 2)
        if "--dask-env" in sys.argv:
            runs["batch_1_worker_dask_env"] = batch(root, work / "b1d", 1, environ=dask_environ)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    figures = {name: {"seconds": round(run.wall, 2), "scans_per_minute": round(60 * count / run.wall, 1),
                      "cpu_seconds": round(run.cpu, 2), "sum_of_per_scan_seconds": round(scans, 2),
                      "load_average_1min": [round(v, 2) for v in run.load]}
               for name, (run, scans) in runs.items()}
    wall = {name: run.wall for name, (run, _) in runs.items()}
    cpu = {name: run.cpu for name, (run, _) in runs.items()}
    direct_wall = (wall["direct"] + wall["direct_again"]) / 2
    direct_cpu = (cpu["direct"] + cpu["direct_again"]) / 2
    figures["overhead_1_worker_vs_direct"] = round(wall["batch_1_worker"] / direct_wall - 1, 4)
    figures["cpu_overhead_1_worker_vs_direct"] = round(cpu["batch_1_worker"] / direct_cpu - 1, 4)
    figures["cpu_overhead_2_workers_vs_direct"] = round(cpu["batch_2_workers"] / direct_cpu - 1, 4)
    if "batch_1_worker_dask_env" in wall:
        figures["overhead_1_worker_dask_env_vs_direct"] = round(wall["batch_1_worker_dask_env"] / direct_wall - 1, 4)
    # The 1-worker wall time against the time its worker spent in the scans themselves (start-up,
    # scheduling, hashing, manifests): the part of the overhead that does not scale with the load.
    run, scans = runs["batch_1_worker"]
    figures["engine_share_of_1_worker_wall"] = round((run.wall - scans) / run.wall, 4)
    figures["speedup_2_workers_vs_1"] = round(wall["batch_1_worker"] / wall["batch_2_workers"], 3)
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()
    result = {"scans": count, "levels": LEVELS, "scan_size": "120x140 range image", "commit": commit,
              "cpus": os.cpu_count(), "thumbnails": "written by every run (direct and batch)",
              "note": "shared machine under load from other jobs (load_average_1min: at the start and end "
                      "of each run): wall times are noisy, CPU times less so", **figures}
    for name, (run, _) in runs.items():
        print(f"{name:24s} {run.wall:7.1f} s  {60 * count / run.wall:6.1f} scans/min  CPU {run.cpu:7.1f} s  "
              f"load {run.load[0]:.1f} -> {run.load[1]:.1f}")
    print(f"overhead of the engine (1 worker vs the mean of the two direct runs): wall "
          f"{figures['overhead_1_worker_vs_direct']:+.1%}, CPU {figures['cpu_overhead_1_worker_vs_direct']:+.1%}"
          f" (2 workers: CPU {figures['cpu_overhead_2_workers_vs_direct']:+.1%}); 2 workers vs 1: "
          f"x{figures['speedup_2_workers_vs_1']:.2f}; time outside the scans in the 1-worker run: "
          f"{figures['engine_share_of_1_worker_wall']:.1%} of its wall time")
    out = Path(__file__).parent / "results" / "batch.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--direct"]:
        run, work = direct(Path(sys.argv[2]), Path(sys.argv[3]))
        print(json.dumps({"wall": run.wall, "cpu": run.cpu, "load": run.load, "work": work}))
    else:
        main()
