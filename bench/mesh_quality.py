"""Mesh quality of registrations: fold-over repair and lip-seam closing on vs off.

Registers every scan of a small synthetic database (default: 3 people x 7 expressions, face
framing, ground-truth iBUG-68 landmarks, 2 holes per scan on average; generated once into the
cache) and james of the menpo3d sample (its own landmarks, and the template's landmarks matched
onto it as in the demo), each twice: with the default repair (:func:`facereg.registration.quality.untangle`
and :func:`facereg.registration.mouth.close_lip_seam`) and without (``repair_folds=False,
close_seam=False, fill_holes=False``, the registration before). Per scan: fold-overs, local flips, smallest angle,
sliver share, normal jumps (:func:`facereg.registration.quality.mesh_quality`), coverage, the
widest lip-seam gap and the time (the ratio repaired / plain measured in the same run).

The landmark-edit check moves james's right mouth corner (``lip_outer_00``) 8 mm along the
mouth line and registers again: largest distance (mm) of a vertex near that corner from the
scan, and normal jumps within 10 mm of it.

Writes bench/results/mesh_quality.json.

    PYTHONPATH=src .venv/bin/python bench/mesh_quality.py [--dataset DIR]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from facereg.io import load_mesh
from facereg.io.landmarks import Landmarks, read_landmarks
from facereg.paths import cache_dir
from facereg.registration import register
from facereg.registration.mouth import lip_seam_paths, seam_gaps
from facereg.registration.quality import mesh_quality, normal_jump_count

EXPRESSIONS = ("neutral", "joy", "sadness", "surprise", "anger", "disgust", "fear")


def dataset() -> Path:
    root = cache_dir() / "bench" / "synth_quality"
    if not (root / "manifest.json").is_file():
        from facereg.datasets.synth import synthesize_dataset

        synthesize_dataset(root, subjects=3, seed=1, expressions=EXPRESSIONS, workers=2, progress=False,
                           preview=False)
    return root


def measure(mesh, landmarks, **options) -> dict:
    start = time.perf_counter()
    registration = register(mesh, landmarks, base="ibug68", levels=4, **options)
    seconds = time.perf_counter() - start
    row = mesh_quality(registration.vertices, registration.faces, fold_mask=registration.fold_mask)
    paths = lip_seam_paths(registration.base, registration.faces)
    row.update(coverage=round(registration.coverage, 4), seconds=round(seconds, 2),
               seam_gap_max_mm=round(float(seam_gaps(registration.vertices, paths).max()), 3))
    return row


def both(mesh, landmarks) -> dict:
    return {"repaired": measure(mesh, landmarks), "plain": measure(mesh, landmarks, repair_folds=False,
                                                                   close_seam=False, fill_holes=False)}


def corner_edit(mesh, landmarks) -> dict:
    names = list(landmarks.names)
    corner, other = names.index("lip_outer_00"), names.index("lip_outer_06")
    positions = np.array(landmarks.positions, dtype=np.float64)
    direction = positions[corner] - positions[other]
    positions[corner] += 8.0 * direction / np.linalg.norm(direction)
    edited = Landmarks(scheme=landmarks.scheme, names=landmarks.names, positions=positions)
    result = {}
    for label, options in (("repaired", {}), ("plain", {"repair_folds": False, "close_seam": False})):
        registration = register(mesh, edited, base="ibug68", levels=4, **options)
        near = np.linalg.norm(registration.vertices - positions[corner], axis=1) < 10.0
        distance = mesh.closest_points(registration.vertices[near]).distance_mm
        faces = registration.faces[near[registration.faces].all(axis=1)]
        result[label] = {"max_off_scan_mm": round(float(distance.max()), 3),
                         "normal_jumps_near_corner": normal_jump_count(registration.vertices, faces),
                         "fold_overs": registration.fold_count}
    return result


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--dataset", type=Path, default=None)
    args = parser.parse_args()
    root = args.dataset or dataset()
    rows = {}
    for subject in sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("s")):
        for expression in EXPRESSIONS:
            path = root / subject / f"{expression}.obj"
            if not path.is_file():
                continue
            mesh = load_mesh(path, unit="mm", load_texture=False)
            rows[f"{subject}/{expression}"] = both(mesh, read_landmarks(root / subject / f"{expression}.landmarks.json"))
            print(subject, expression, {k: v["fold_overs"] for k, v in rows[f"{subject}/{expression}"].items()},
                  flush=True)
    from facereg.datasets.sample import load_sample
    from facereg.landmarks.match import match_landmarks

    sample = load_sample()
    james = {"own_landmarks": both(sample.james, sample.james_landmarks)}
    matched = match_landmarks(sample.template, sample.template_landmarks, sample.james).landmarks
    james["template_matched_landmarks"] = both(sample.james, matched)
    james["corner_edit_8mm"] = corner_edit(sample.james, sample.james_landmarks)
    print("james", json.dumps(james), flush=True)

    def summary(kind):
        values = [row[kind] for row in rows.values()]
        folds = np.array([v["fold_overs"] for v in values])
        return {"fold_overs_total": int(folds.sum()), "fold_overs_mean": round(float(folds.mean()), 2),
                "fold_overs_max": int(folds.max()), "scans_over_5": int((folds > 5).sum()),
                "local_flips_total": int(sum(v["local_flips"] for v in values)),
                "normal_jumps_mean": round(float(np.mean([v["normal_jumps"] for v in values])), 1),
                "min_angle_deg": float(min(v["min_angle_deg"] for v in values)),
                "sliver_share_mean": round(float(np.mean([v["sliver_share"] for v in values])), 5),
                "coverage_mean": round(float(np.mean([v["coverage"] for v in values])), 4),
                "seconds_mean": round(float(np.mean([v["seconds"] for v in values])), 2)}

    result = {"dataset": str(root), "scans": len(rows), "repaired": summary("repaired"), "plain": summary("plain"),
              "time_ratio_repaired_over_plain": round(summary("repaired")["seconds_mean"]
                                                      / max(summary("plain")["seconds_mean"], 1e-9), 2),
              "james": james, "per_scan": rows,
              "note": "times measured on a shared 2-core machine (other jobs running): noisy"}
    out = Path(__file__).parent / "results" / "mesh_quality.json"
    out.write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: result[k] for k in ("scans", "repaired", "plain", "time_ratio_repaired_over_plain")}, indent=1))


if __name__ == "__main__":
    main()
