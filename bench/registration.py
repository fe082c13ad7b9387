"""Registration by subdivision vs template fitting by non-rigid ICP (trimesh), same landmarks.

On a few synthetic scans (facereg.datasets.synth, ground-truth iBUG-68 landmarks) it measures, for
facereg.registration.register and for trimesh.registration.nricp_amberg / nricp_sumner (defaults)
fitting a template given the same landmarks:

* correspondence error (mm): vertex i of two registrations (same person neutral vs surprise; two
  people, neutral) mapped through the ground truth onto the ICT generic neutral mesh;
* surface distance (mm) from the registered vertices to the scan;
* time (s; ours: best of 3, NICP: one run each).

Template for NICP: the menpo3d template face (a real face independent of ICT) resampled by our own
level-3 registration (4,412 vertices; its first 68 vertices are its iBUG landmarks), similarity-
aligned to each scan on the landmarks first. Writes bench/results/registration.json.

    PYTHONPATH=src .venv/bin/python bench/registration.py
"""

from __future__ import annotations

import json
import sys
import time
import timeit
from pathlib import Path

import numpy as np

from facereg.io import load_mesh
from facereg.io.landmarks import read_landmarks
from facereg.models.ict import load_ict
from facereg.paths import cache_dir, shared_dir
from facereg.registration import FALLBACK, PROJECTED, register
from facereg.registration.evaluate import reference_points
from facereg.registration.rigid import robust_similarity

SCANS = [("s00", "neutral"), ("s00", "surprise"), ("s01", "neutral")]
PAIRS = {"same_person": (0, 1), "across_people": (0, 2)}
LEVELS = 4


def dataset() -> Path:
    root = cache_dir() / "bench" / "synth_reg"
    if not (root / "manifest.json").is_file():
        from facereg.datasets.synth import synthesize_dataset

        synthesize_dataset(root, subjects=3, seed=5, expressions=("neutral", "joy", "surprise"),
                           workers=2, progress=False, preview=False)
    return root


def template():
    menpo = shared_dir() / "data" / "menpo3d-sample"
    mesh = load_mesh(menpo / "template.ply")
    landmarks = read_landmarks(menpo / "template.ljson")
    registration = register(mesh, landmarks, levels=3)
    return registration.vertices, registration.faces, np.arange(68)


def to_reference(scan, gt, face, bary, ict):
    return reference_points(scan.faces, face, bary, gt["vertex_face"], gt["vertex_barycentric"],
                            ict.neutral, ict.faces)


def main() -> None:
    import trimesh
    import trimesh.registration as tr

    root = dataset()
    ict = load_ict()
    t_vertices, t_faces, t_landmarks = template()
    results = {"scans": [f"{s}/{e}" for s, e in SCANS], "levels": LEVELS,
               "template_vertices": len(t_vertices), "methods": {}}
    mapped = {"ours": [], "nricp_amberg": [], "nricp_sumner": []}
    surface = {k: [] for k in mapped}
    times = {k: [] for k in mapped}
    for subject, expression in SCANS:
        scan = load_mesh(root / subject / f"{expression}.obj", unit="mm")
        landmarks = read_landmarks(root / subject / f"{expression}.landmarks.json")
        with np.load(root / subject / f"{expression}.gt.npz") as npz:
            gt = {k: npz[k] for k in npz.files}
        register(scan, landmarks, levels=LEVELS)     # warm caches (embree scene, AABB tree)
        times["ours"].append(min(timeit.repeat(lambda: register(scan, landmarks, levels=LEVELS),
                                               number=1, repeat=3)))
        ours = register(scan, landmarks, levels=LEVELS)
        on_scan = (ours.status & (PROJECTED | FALLBACK)) > 0
        p, valid = to_reference(scan, gt, ours.scan_face, ours.scan_barycentric, ict)
        mapped["ours"].append((p, valid & on_scan))
        surface["ours"].append(float(scan.closest_points(ours.vertices[on_scan]).distance_mm.mean()))
        fit = robust_similarity(t_vertices[t_landmarks], landmarks.positions)
        source = trimesh.Trimesh(t_vertices @ fit.matrix[:3, :3].T + fit.matrix[:3, 3], t_faces,
                                 process=False)
        target = scan.trimesh
        for name, method in (("nricp_amberg", tr.nricp_amberg), ("nricp_sumner", tr.nricp_sumner)):
            started = time.perf_counter()
            out = method(source, target, source_landmarks=t_landmarks,
                         target_positions=landmarks.positions)
            times[name].append(time.perf_counter() - started)
            out = np.asarray(out[-1] if isinstance(out, list) else out)
            closest = scan.closest_points(out)
            near = closest.distance_mm < 2.0      # vertices that found the scan surface
            p, valid = to_reference(scan, gt, closest.face_index, closest.barycentric, ict)
            mapped[name].append((p, valid & near))
            surface[name].append(float(closest.distance_mm.mean()))
            print(f"{subject}/{expression} {name}: {times[name][-1]:.1f} s", file=sys.stderr)
        print(f"{subject}/{expression} ours: {times['ours'][-1]:.2f} s", file=sys.stderr)
    for name in mapped:
        entry = {"time_s_mean": float(np.mean(times[name])), "surface_distance_mm": float(np.mean(surface[name]))}
        for pair, (i, j) in PAIRS.items():
            (pa, va), (pb, vb) = mapped[name][i], mapped[name][j]
            both = va & vb
            error = np.linalg.norm(pa[both] - pb[both], axis=1)
            entry[pair] = {"mean_mm": float(error.mean()), "median_mm": float(np.median(error)),
                           "p95_mm": float(np.percentile(error, 95)), "vertices": int(both.sum()),
                           "of": int(len(both))}
        entry["correspondence_mean_mm"] = float(np.mean([entry[p]["mean_mm"] for p in PAIRS]))
        results["methods"][name] = entry
    ours = results["methods"]["ours"]
    for name in ("nricp_amberg", "nricp_sumner"):
        peer = results["methods"][name]
        results[f"speedup_vs_{name}"] = peer["time_s_mean"] / ours["time_s_mean"]
        results[f"error_ratio_vs_{name}"] = ours["correspondence_mean_mm"] / peer["correspondence_mean_mm"]
    for name, entry in results["methods"].items():
        print(f"{name:13s} corr {entry['correspondence_mean_mm']:.2f} mm (same {entry['same_person']['mean_mm']:.2f}, "
              f"across {entry['across_people']['mean_mm']:.2f}), surface {entry['surface_distance_mm']:.3f} mm, "
              f"{entry['time_s_mean']:.2f} s")
    for name in ("nricp_amberg", "nricp_sumner"):
        print(f"vs {name}: {results[f'speedup_vs_{name}']:.0f}x faster, error ratio "
              f"{results[f'error_ratio_vs_{name}']:.2f}")
    out = Path(__file__).parent / "results" / "registration.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
