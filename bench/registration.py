"""Registration by subdivision vs template fitting by non-rigid ICP (trimesh), same landmarks.

On a few synthetic scans (facereg.datasets.synth, ground-truth iBUG-68 landmarks) it measures, for
facereg.registration.register and for trimesh.registration.nricp_amberg / nricp_sumner (defaults)
fitting a template given the same landmarks:

* correspondence error (mm): vertex i of two registrations (same person neutral vs surprise; two
  people, neutral) mapped through the ground truth onto the ICT generic neutral mesh;
* surface distance (mm) from the registered vertices to the scan;
* time (s; ours: best of 3, NICP: one run each) and the time ratio peer / ours.

Templates for NICP, both the menpo3d template face (a real face independent of ICT), similarity-
aligned to each scan on the landmarks first:

* ``4k``: resampled by our own level-3 registration (4,412 vertices; its first 68 vertices are
  its iBUG landmarks); methods ``nricp_amberg`` / ``nricp_sumner``;
* ``10k``: the template decimated by libigl (quadric edge collapse) to 20,000 faces (~10,170
  vertices, the size the issue quotes), its landmarks the nearest decimated vertices to the 68
  template landmarks; methods ``nricp_amberg_10k`` / ``nricp_sumner_10k``.

Ours is also evaluated over every scan of the bench dataset (3 people x neutral/joy/surprise:
same-person pairs neutral vs each expression, across-people pairs first person vs each other
with the same expression) with per-zone mean / p95 / share above 10 mm
(:func:`facereg.registration.evaluate.vertex_zones`): ``ours_all_pairs``.
Writes bench/results/registration.json.

    PYTHONPATH=src .venv/bin/python bench/registration.py [--peers all|4k]

``--peers 4k`` leaves out the two 10k-template NICP runs (about 75 % of the bench's time; on a
loaded machine they alone take over half an hour): a smaller setting for when the full run
would not finish; the JSON then says ``"peers": "4k"``.
"""

from __future__ import annotations

import argparse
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
from facereg.registration.evaluate import error_table, reference_points, vertex_levels, vertex_zones
from facereg.registration.rigid import robust_similarity

SCANS = [("s00", "neutral"), ("s00", "surprise"), ("s01", "neutral")]
ALL_SUBJECTS, ALL_EXPRESSIONS = ("s00", "s01", "s02"), ("neutral", "joy", "surprise")
PAIRS = {"same_person": (0, 1), "across_people": (0, 2)}
LEVELS = 4


def dataset() -> Path:
    root = cache_dir() / "bench" / "synth_reg"
    if not (root / "manifest.json").is_file():
        from facereg.datasets.synth import synthesize_dataset

        synthesize_dataset(root, subjects=3, seed=5, expressions=("neutral", "joy", "surprise"),
                           workers=2, progress=False, preview=False)
    return root


def templates() -> dict:
    """name -> (vertices, faces, landmark vertex indices) of the NICP templates."""
    import igl

    menpo = shared_dir() / "data" / "menpo3d-sample"
    mesh = load_mesh(menpo / "template.ply")
    landmarks = read_landmarks(menpo / "template.ljson")
    registration = register(mesh, landmarks, levels=3)
    out = {"4k": (registration.vertices, registration.faces, np.arange(68))}
    decimated = igl.decimate(mesh.vertices, mesh.faces, 20000)
    vertices, faces = np.asarray(decimated[-4], dtype=np.float64), np.asarray(decimated[-3], dtype=np.int64)
    used = np.unique(faces)
    remap = np.full(len(vertices), -1)
    remap[used] = np.arange(len(used))
    vertices, faces = vertices[used], remap[faces]
    from scipy.spatial import cKDTree

    out["10k"] = (vertices, faces, cKDTree(vertices).query(landmarks.positions)[1])
    return out


def ours_all_pairs(root, ict) -> dict:
    """Ours over every bench scan: same-person and across-people summaries with per-zone tables."""
    from facereg.registration import load_base, subdivide

    base = load_base("ibug68")
    topology = subdivide(base, LEVELS)
    zones, levels = vertex_zones(base, topology), vertex_levels(topology)
    mapped, coverage = {}, []
    for subject in ALL_SUBJECTS:
        for expression in ALL_EXPRESSIONS:
            scan = load_mesh(root / subject / f"{expression}.obj", unit="mm", load_texture=False)
            landmarks = read_landmarks(root / subject / f"{expression}.landmarks.json")
            with np.load(root / subject / f"{expression}.gt.npz") as npz:
                gt = {k: npz[k] for k in npz.files}
            reg = register(scan, landmarks, base=base, levels=LEVELS)
            on_scan = (reg.status & (PROJECTED | FALLBACK)) > 0
            p, valid = to_reference(scan, gt, reg.scan_face, reg.scan_barycentric, ict)
            mapped[subject, expression] = (p, valid & on_scan)
            coverage.append(float(on_scan.mean()))
    pairs = {"same_person": [((s, "neutral"), (s, e)) for s in ALL_SUBJECTS for e in ALL_EXPRESSIONS[1:]],
             "across_people": [((ALL_SUBJECTS[0], e), (s, e)) for e in ALL_EXPRESSIONS for s in ALL_SUBJECTS[1:]]}
    out = {"scans": len(mapped), "coverage_mean": float(np.mean(coverage))}
    for kind, items in pairs.items():
        errors, where = [], []
        for a, b in items:
            both = mapped[a][1] & mapped[b][1]
            errors.append(np.linalg.norm(mapped[a][0][both] - mapped[b][0][both], axis=1))
            where.append(np.flatnonzero(both))
        flat = np.concatenate(errors)
        out[kind] = {"pairs": len(items), "mean_mm": float(flat.mean()), "median_mm": float(np.median(flat)),
                     "p95_mm": float(np.percentile(flat, 95)), "over_15mm": float((flat > 15).mean()),
                     "coverage_pair": float(np.mean([len(w) / topology.vertex_count for w in where])),
                     "by_zone": error_table(errors, [zones[w] for w in where]),
                     "by_level": error_table(errors, [levels[w] for w in where])}
    return out


def to_reference(scan, gt, face, bary, ict):
    return reference_points(scan.faces, face, bary, gt["vertex_face"], gt["vertex_barycentric"],
                            ict.neutral, ict.faces)


def main() -> None:
    import trimesh
    import trimesh.registration as tr

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--peers", choices=("all", "4k"), default="all",
                        help="NICP templates to run: both (default) or only the 4k one")
    args = parser.parse_args()
    root = dataset()
    ict = load_ict()
    nicp_templates = templates()
    if args.peers == "4k":
        del nicp_templates["10k"]
    suffix = {"4k": "", "10k": "_10k"}
    peers = [f"{m}{suffix[t]}" for t in nicp_templates for m in ("nricp_amberg", "nricp_sumner")]
    results = {"scans": [f"{s}/{e}" for s, e in SCANS], "levels": LEVELS, "peers": args.peers,
               "template_vertices": {t: len(v[0]) for t, v in nicp_templates.items()}, "methods": {}}
    mapped = {"ours": [], **{name: [] for name in peers}}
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
        results.setdefault("ours_vertices", ours.vertex_count)
        target = scan.trimesh
        aligned = {}
        for tname, (t_vertices, t_faces, t_landmarks) in nicp_templates.items():
            fit = robust_similarity(t_vertices[t_landmarks], landmarks.positions)
            aligned[tname] = trimesh.Trimesh(t_vertices @ fit.matrix[:3, :3].T + fit.matrix[:3, 3], t_faces,
                                             process=False)
        for name in peers:
            tname = "10k" if name.endswith("_10k") else "4k"
            source, t_landmarks = aligned[tname], nicp_templates[tname][2]
            method = tr.nricp_amberg if name.startswith("nricp_amberg") else tr.nricp_sumner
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
    for name in peers:
        peer = results["methods"][name]
        results[f"speedup_vs_{name}"] = peer["time_s_mean"] / ours["time_s_mean"]
        results[f"error_ratio_vs_{name}"] = ours["correspondence_mean_mm"] / peer["correspondence_mean_mm"]
    results["ours_all_pairs"] = ours_all_pairs(root, ict)
    for name, entry in results["methods"].items():
        print(f"{name:13s} corr {entry['correspondence_mean_mm']:.2f} mm (same {entry['same_person']['mean_mm']:.2f}, "
              f"across {entry['across_people']['mean_mm']:.2f}), surface {entry['surface_distance_mm']:.3f} mm, "
              f"{entry['time_s_mean']:.2f} s")
    for name in peers:
        print(f"vs {name}: {results[f'speedup_vs_{name}']:.0f}x faster, error ratio "
              f"{results[f'error_ratio_vs_{name}']:.2f}")
    for kind in ("same_person", "across_people"):
        entry = results["ours_all_pairs"][kind]
        zones = ", ".join(f"{z} {v['mean_mm']:.2f}/{v['p95_mm']:.1f}" for z, v in entry["by_zone"].items())
        print(f"ours all pairs {kind}: mean {entry['mean_mm']:.2f} p95 {entry['p95_mm']:.2f} mm; "
              f"zones mean/p95 {zones}")
    out = Path(__file__).parent / "results" / "registration.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
