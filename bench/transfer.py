"""Benchmark: expression transfer A -> B on the synthetic database vs B's real registered expression.

    PYTHONPATH=src .venv/bin/python bench/transfer.py [--registered DIR] [--subjects 4] [--pairs 12]

Without --registered, a synthetic scan database of --subjects people (facereg.datasets.synth, seed
0) is generated and registered (ground-truth landmarks, ibug68 base, 4 levels) under
$FACEREG_CACHE/bench/transfer/ (reused when already there). Then, for every ordered pair of people
(up to --pairs), every expression of A is transferred onto B's neutral (plain, scaled and
deformation transfer) and compared with B's own registered expression, on the vertices where that
is measured (not OUTSIDE): mean and 95th-percentile vertex error in mm, against the no-motion
baseline. This is done twice: with A's displacements at vertices off the scan filled harmonically
(the default) and without (the garbage kept), to show what the fill gains.

Prints the Markdown table (what `facereg evaluate transfer DIR` prints) and writes
bench/results/transfer.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from facereg.animation import evaluate_transfer
from facereg.paths import cache_dir
from facereg.registration.dataset import open_registered

RESULTS = Path(__file__).resolve().parent / "results" / "transfer.json"


def registered_database(subjects: int, *, workers: int = 2) -> Path:
    """The cached registered synthetic database of `subjects` people (made when missing)."""
    from facereg.datasets.synth import synthesize_dataset
    from facereg.registration.dataset import register_dataset

    root = cache_dir() / "bench" / "transfer" / f"synth{subjects}"
    scans, registered = root / "scans", root / "registered"
    if not (registered / "manifest.json").is_file():
        if not (scans / "manifest.json").is_file():
            synthesize_dataset(scans, subjects=subjects, seed=0, workers=workers, progress=True)
        register_dataset(scans, registered, landmarks="truth", base="ibug68", levels=4, workers=workers)
    return registered


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--registered", type=Path, default=None, help="registered-dataset folder to use")
    parser.add_argument("--subjects", type=int, default=4)
    parser.add_argument("--pairs", type=int, default=12, help="ordered pairs A -> B (4 people have 12)")
    args = parser.parse_args()

    registered = args.registered or registered_database(args.subjects)
    runs = {}
    for fill in (True, False):
        start = time.perf_counter()
        evaluation = evaluate_transfer(registered, max_pairs=args.pairs, fill=fill)
        seconds = time.perf_counter() - start
        runs["filled" if fill else "unfilled"] = (evaluation, seconds)
    evaluation, seconds = runs["filled"]
    print(evaluation.markdown())
    unfilled = runs["unfilled"][0].summary()
    print("Without filling the source's displacements at vertices off the scan (OUTSIDE):\n")
    print("| method | mean error | 95th percentile |\n|---|---:|---:|")
    for method, (mean, p95) in unfilled.items():
        print(f"| {method} | {mean:.3f} | {p95:.3f} |")

    def summary(ev):
        return {method: {"mean_mm": round(mean, 4), "p95_mm": round(p95, 4)} for method, (mean, p95) in
                ev.summary().items()}

    records = evaluation.records
    result = {
        "benchmark": "evaluate_transfer", "registered": str(registered), "pairs": [list(p) for p in evaluation.pairs],
        "expressions": list(dict.fromkeys(r.expression for r in records)),
        "summary": summary(evaluation), "summary_without_fill": summary(runs["unfilled"][0]),
        "by_expression": {e: {m: {"mean_mm": round(float(np.mean([r.mean_mm for r in records
                                                                     if r.expression == e and r.method == m])), 4),
                                  "p95_mm": round(float(np.mean([r.p95_mm for r in records
                                                                 if r.expression == e and r.method == m])), 4)}
                              for m in summary(evaluation)}
                          for e in dict.fromkeys(r.expression for r in records)},
        "vertex_count": int(open_registered(registered).manifest["vertex_count"]),
        "compared_vertices_mean": round(float(np.mean([r.vertex_count for r in records])), 1),
        "seconds": round(seconds, 2), "seconds_without_fill": round(runs["unfilled"][1], 2),
        "load_average": [round(x, 2) for x in os.getloadavg()], "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=1) + "\n")
    print(f"\nwrote {RESULTS} ({seconds:.1f} s per evaluation)")


if __name__ == "__main__":
    main()
