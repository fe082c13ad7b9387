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

The mouth check renders james and the template (each with its own landmarks) from the front on
magenta: background pixels in 13 mm windows at the outer mouth corners and over the whole mouth,
and the widest gap left between each corner's two border stretches (the slivers beside the seam).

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


def mouth_background(mesh, landmarks) -> dict:
    """Background pixels (magenta) seen through the mouth of a registration rendered from the front:
    13 mm windows at the outer corners (as tests/registration/test_mesh_quality.py) and a 60 mm window
    over the whole mouth; and the widest gap between each corner's two border stretches (mm)."""
    from facereg.registration.mouth import corner_stretches
    from facereg.render.raster import Camera, render_mesh

    registration = register(mesh, landmarks, base="ibug68", levels=4)
    vertices, names = registration.vertices, list(registration.base.point_names)

    def magenta(center, distance_mm, fov_deg, size, window):
        camera = Camera(center=center, distance_mm=distance_mm, yaw_deg=0.0, pitch_deg=0.0, fov_deg=fov_deg)
        image = render_mesh(vertices, registration.faces, camera=camera, size=size, background=(255, 0, 255))
        return int(np.all(image[window] == [255, 0, 255], axis=2).sum())

    corners = [names.index("lip_outer_00"), names.index("lip_outer_06")]
    result = {f"corner_{side}": magenta(vertices[k], 60.0, 25.0, 400, np.s_[100:300, 100:300])
              for side, k in zip(("right", "left"), corners)}
    result["mouth"] = magenta(vertices[corners].mean(axis=0), 90.0, 40.0, 600, np.s_[200:400, 100:500])
    gaps = []
    for held, moving in corner_stretches(registration.base, registration.faces) or ():
        a, b = vertices[held][:-1], vertices[held][1:]
        points = vertices[moving]
        t = np.clip(np.einsum("kij,ij->ki", points[:, None] - a[None], b - a) / ((b - a) ** 2).sum(axis=1), 0, 1)
        gaps.append(round(float(np.linalg.norm(points[:, None] - (a[None] + t[..., None] * (b - a)[None]),
                                               axis=2).min(axis=1).max()), 3))
    result["corner_gap_max_mm"] = gaps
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
    james["mouth_background_px"] = {"james": mouth_background(sample.james, sample.james_landmarks),
                                    "template": mouth_background(sample.template, sample.template_landmarks)}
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
