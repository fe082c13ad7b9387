"""Benchmark: synthesize the full synthetic scan database (default 30 subjects x 7 expressions).

    .venv/bin/python bench/synth.py [--subjects 30] [--workers 2] [--width 300 --height 360]

Writes the dataset to a temporary folder (deleted afterwards unless --keep DIR), prints seconds
per scan and the full-set time, and writes bench/results/synth.json (with the machine's load
average before and after, since the machine may be shared).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from facereg.datasets.synth import open_dataset, synthesize_dataset

RESULTS = Path(__file__).resolve().parent / "results" / "synth.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=30)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--width", type=int, default=300)
    parser.add_argument("--height", type=int, default=360)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--keep", type=Path, default=None, help="write the dataset here and keep it")
    args = parser.parse_args()

    root = args.keep or Path(tempfile.mkdtemp(prefix="facereg-bench-synth-")) / "db"
    load_before = os.getloadavg()
    start = time.perf_counter()
    synthesize_dataset(root, subjects=args.subjects, seed=args.seed, width=args.width, height=args.height,
                       workers=args.workers, progress=True)
    seconds = time.perf_counter() - start
    load_after = os.getloadavg()
    dataset = open_dataset(root)
    scans = dataset.manifest["scans"]
    vertices = np.array([s["vertices"] for s in scans])
    visible = np.array([s["visible_landmarks"] for s in scans])
    size_mb = sum(f.stat().st_size for f in root.rglob("*") if f.is_file()) / 1e6
    result = {
        "benchmark": "synthesize_dataset", "subjects": args.subjects, "expressions": len(dataset.expressions),
        "scans": len(scans), "workers": args.workers, "width": args.width, "height": args.height,
        "total_seconds": round(seconds, 2), "seconds_per_scan": round(seconds / len(scans), 3),
        "worker_seconds_per_scan": round(seconds * args.workers / len(scans), 3),
        "vertices_min": int(vertices.min()), "vertices_median": int(np.median(vertices)),
        "vertices_max": int(vertices.max()), "visible_landmarks_min": int(visible.min()),
        "visible_landmarks_median": float(np.median(visible)), "dataset_mb": round(size_mb, 1),
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in load_after],
        "cpus": os.cpu_count(), "python": platform.python_version(),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=1) + "\n")
    print(f"synth: {len(scans)} scans in {seconds:.1f} s with {args.workers} workers = "
          f"{seconds / len(scans):.2f} s per scan (wall), {seconds * args.workers / len(scans):.2f} "
          f"worker-s per scan; vertices {vertices.min()}-{vertices.max()} (median {int(np.median(vertices))}); "
          f"{size_mb:.0f} MB; load average {load_before[0]:.2f} -> {load_after[0]:.2f}")
    if args.keep is None:
        shutil.rmtree(root.parent, ignore_errors=True)


if __name__ == "__main__":
    main()
