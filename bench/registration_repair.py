"""Correspondence error of our registration with and without the mesh repairs, in one run.

On the 3 people x neutral/joy/surprise synthetic scans of bench/registration.py (ground-truth
iBUG-68 landmarks, levels 4), :func:`facereg.registration.register` is run in three settings:

* ``default``: fold-over repair (``untangle``), closed lip seam and eyeball proxy (the defaults);
* ``no_repair``: ``repair_folds=False, close_seam=False, fill_holes=False`` (eyeball proxy still on; the "plain" of
  bench/mesh_quality.py);
* ``plain``: ``repair_folds=False, close_seam=False, eye_proxy=False, fill_holes=False`` (the
  registration before these four were added).

For each: the correspondence error of bench/registration.py's table (mean of s00 neutral vs
surprise and s00 vs s01 neutral), the same-person / across-people summaries over all pairs
(as ``ours_all_pairs`` there, with per-zone mean / p95), fold-overs per scan, coverage and time per
scan (one run each, shared machine: noisy). Writes bench/results/registration_repair.json.

    PYTHONPATH=src .venv/bin/python bench/registration_repair.py
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from registration import ALL_EXPRESSIONS, ALL_SUBJECTS, LEVELS, PAIRS, SCANS, dataset, to_reference  # noqa: E402

from facereg.io import load_mesh  # noqa: E402
from facereg.io.landmarks import read_landmarks  # noqa: E402
from facereg.models.ict import load_ict  # noqa: E402
from facereg.registration import FALLBACK, PROJECTED, load_base, register, subdivide  # noqa: E402
from facereg.registration.evaluate import error_table, vertex_zones  # noqa: E402

VARIANTS = {"default": {}, "no_repair": {"repair_folds": False, "close_seam": False, "fill_holes": False},
            "plain": {"repair_folds": False, "close_seam": False, "eye_proxy": False, "fill_holes": False}}


def summary(errors: list, zones: list) -> dict:
    flat = np.concatenate(errors)
    return {"pairs": len(errors), "mean_mm": float(flat.mean()), "median_mm": float(np.median(flat)),
            "p95_mm": float(np.percentile(flat, 95)), "over_15mm": float((flat > 15).mean()),
            "by_zone": error_table(errors, zones)}


def main() -> None:
    root, ict = dataset(), load_ict()
    base = load_base("ibug68")
    zones = vertex_zones(base, subdivide(base, LEVELS))
    scans = {}
    for subject in ALL_SUBJECTS:
        for expression in ALL_EXPRESSIONS:
            scan = load_mesh(root / subject / f"{expression}.obj", unit="mm", load_texture=False)
            landmarks = read_landmarks(root / subject / f"{expression}.landmarks.json")
            with np.load(root / subject / f"{expression}.gt.npz") as npz:
                scans[subject, expression] = (scan, landmarks, {k: npz[k] for k in npz.files})
    register(*scans[SCANS[0]][:2], base=base, levels=LEVELS)      # warm caches (embree scene, AABB tree)
    pairs = {"same_person": [((s, "neutral"), (s, e)) for s in ALL_SUBJECTS for e in ALL_EXPRESSIONS[1:]],
             "across_people": [((ALL_SUBJECTS[0], e), (s, e)) for e in ALL_EXPRESSIONS for s in ALL_SUBJECTS[1:]]}
    results = {"scans": len(scans), "levels": LEVELS, "variants": {}}
    for variant, options in VARIANTS.items():
        mapped, seconds, folds, coverage = {}, [], [], []
        for key, (scan, landmarks, gt) in scans.items():
            started = time.perf_counter()
            reg = register(scan, landmarks, base=base, levels=LEVELS, **options)
            seconds.append(time.perf_counter() - started)
            folds.append(reg.fold_count)
            on_scan = (reg.status & (PROJECTED | FALLBACK)) > 0
            coverage.append(float(on_scan.mean()))
            p, valid = to_reference(scan, gt, reg.scan_face, reg.scan_barycentric, ict)
            mapped[key] = (p, valid & on_scan)

        def errors(a, b):
            both = mapped[a][1] & mapped[b][1]
            return np.linalg.norm(mapped[a][0][both] - mapped[b][0][both], axis=1), np.flatnonzero(both)

        table = {pair: float(errors(SCANS[i], SCANS[j])[0].mean()) for pair, (i, j) in PAIRS.items()}
        entry = {"table_correspondence_mean_mm": float(np.mean(list(table.values()))),
                 "table_pairs_mean_mm": table, "seconds_mean": float(np.mean(seconds)),
                 "fold_overs_mean": float(np.mean(folds)), "fold_overs_max": int(np.max(folds)),
                 "coverage_mean": float(np.mean(coverage))}
        for kind, items in pairs.items():
            measured = [errors(a, b) for a, b in items]
            entry[kind] = summary([e for e, _ in measured], [zones[w] for _, w in measured])
        results["variants"][variant] = entry
        print(f"{variant:9s} table corr {entry['table_correspondence_mean_mm']:.3f} mm, all pairs same "
              f"{entry['same_person']['mean_mm']:.3f} / across {entry['across_people']['mean_mm']:.3f} mm "
              f"(p95 {entry['same_person']['p95_mm']:.2f} / {entry['across_people']['p95_mm']:.2f}), "
              f"fold-overs {entry['fold_overs_mean']:.1f}/scan (max {entry['fold_overs_max']}), "
              f"coverage {entry['coverage_mean']:.3f}, {entry['seconds_mean']:.2f} s/scan", flush=True)
    results["note"] = "one run per scan on a shared 2-core machine (other jobs running): times noisy"
    out = Path(__file__).parent / "results" / "registration_repair.json"
    out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
