"""`facereg batch` throughput on Dask: scans per minute with 1 and 2 local workers, and the engine's
overhead against calling the same per-scan function directly in one process.

Data: 5 synthetic people x 7 expressions (35 scans, 120 x 140 range images, ground-truth landmarks
beside each scan), made once in the cache (needs ICT-FaceKit in ../shared). Three runs, each into a
fresh output folder, levels 4, textured OBJ written:

* ``direct``: :func:`facereg.datasets.batch.process_scan` called for every scan in this process
  (load, landmarks, registration, files), no Dask, no manifest;
* ``batch_1_worker`` / ``batch_2_workers``: :func:`facereg.datasets.batch.run_batch` with a
  LocalCluster of 1 / 2 worker processes, wall time including the cluster's start and stop, the
  input hashing and the manifest/report written after every scan;
* ``batch_1_worker_dask_env``: the same 1-worker run with Dask's own worker environment
  (``MALLOC_TRIM_THRESHOLD_=65536``, one BLAS/OpenMP thread) instead of
  :func:`facereg.datasets.batch.worker_environ`: where the engine's overhead was.

overhead = batch_1_worker / direct - 1 (goal of issue 13: <= 5 %); and, less sensitive to the load
changing between runs, the share of the 1-worker run's wall time spent outside the scans themselves
(wall - sum of the per-scan times its records give). The machine is shared: figures are noisy. Writes bench/results/batch.json.

    PYTHONPATH=src .venv/bin/python bench/batch.py
"""

from __future__ import annotations

import json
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


def direct(root: Path, out: Path) -> tuple[float, float]:
    base = load_base("ibug68")
    scans = find_scans(root)
    started, work = time.perf_counter(), 0.0
    for scan in scans:
        record = process_scan({"person": scan.person, "expression": scan.expression, "mesh": str(scan.mesh),
                               "landmarks": str(scan.landmarks), "unit": None, "model": None,
                               "model_landmarks": None, "model_unit": None, "base": base, "levels": LEVELS,
                               "write_obj": True, "out": str(out), "hash": ""})
        assert record["status"] == "ok", record
        work += record["time_s"]
    return time.perf_counter() - started, work


def dask_environ(workers: int) -> dict:
    return {"MALLOC_TRIM_THRESHOLD_": 65536, "OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1}


def batch(root: Path, out: Path, workers: int, *, environ=None) -> tuple[float, float]:
    import facereg.datasets.batch as engine

    ours = engine.worker_environ
    engine.worker_environ = environ or ours
    started = time.perf_counter()
    try:
        result = run_batch(root, out, levels=LEVELS, workers=workers)
    finally:
        engine.worker_environ = ours
    elapsed = time.perf_counter() - started
    assert not result.failed, result.failed[:1]
    return elapsed, sum(r["time_s"] for r in result.records)


def main() -> None:
    root = dataset()
    count = len(find_scans(root))
    work = Path(tempfile.mkdtemp(prefix="facereg-bench-batch-"))
    try:
        runs = {"direct": direct(root, work / "direct"),
                "batch_1_worker": batch(root, work / "b1", 1),
                "batch_2_workers": batch(root, work / "b2", 2),
                "batch_1_worker_dask_env": batch(root, work / "b1d", 1, environ=dask_environ)}
    finally:
        shutil.rmtree(work, ignore_errors=True)
    times = {name: wall for name, (wall, _) in runs.items()}
    figures = {name: {"seconds": round(wall, 2), "scans_per_minute": round(60 * count / wall, 1),
                      "sum_of_per_scan_seconds": round(scans, 2)} for name, (wall, scans) in runs.items()}
    figures["overhead_1_worker_vs_direct"] = round(times["batch_1_worker"] / times["direct"] - 1, 4)
    figures["overhead_1_worker_dask_env_vs_direct"] = round(times["batch_1_worker_dask_env"] / times["direct"] - 1, 4)
    # Less sensitive to the load of other users between runs: the 1-worker wall time against the
    # time its worker spent in the scans themselves (start-up, scheduling, hashing, manifests).
    wall, scans = runs["batch_1_worker"]
    figures["engine_share_of_1_worker_wall"] = round((wall - scans) / wall, 4)
    figures["speedup_2_workers_vs_1"] = round(times["batch_1_worker"] / times["batch_2_workers"], 3)
    import subprocess

    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=Path(__file__).parent).stdout.strip()
    result = {"scans": count, "levels": LEVELS, "scan_size": "120x140 range image", "commit": commit,
              "note": "shared 2-core machine under load from other jobs: figures are noisy", **figures}
    for name, t in times.items():
        print(f"{name:16s} {t:7.1f} s  {60 * count / t:6.1f} scans/min")
    print(f"overhead of the engine (1 worker vs direct): {figures['overhead_1_worker_vs_direct']:+.1%} "
          f"(with Dask's worker environment: {figures['overhead_1_worker_dask_env_vs_direct']:+.1%}); "
          f"2 workers vs 1: x{figures['speedup_2_workers_vs_1']:.2f}; time outside the scans in the 1-worker "
          f"run: {figures['engine_share_of_1_worker_wall']:.1%} of its wall time")
    out = Path(__file__).parent / "results" / "batch.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {out}", file=sys.stderr)


if __name__ == "__main__":
    main()
