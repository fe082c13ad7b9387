"""Benchmark: expression transfer A -> B on the synthetic database vs B's real registered expression.

    PYTHONPATH=src .venv/bin/python bench/transfer.py [--registered DIR] [--subjects 4] [--pairs 12]

Without --registered, a synthetic scan database of --subjects people (facereg.datasets.synth, seed
0) is generated and registered (ground-truth landmarks, ibug68 base, 4 levels) under
$FACEREG_CACHE/bench/transfer/ (reused when already there). Then, for every ordered pair of people
(up to --pairs), every expression of A is transferred onto B's neutral (plain, scaled and
deformation transfer) and compared with B's own registered expression, on the vertices where that
is measured (not OUTSIDE): mean and 95th-percentile vertex error in mm, against the no-motion
baseline. This is done three times: the default (A's displacements at vertices off the scan
filled harmonically, the transferred field smoothed crease-aware over B), without the fill (the
garbage kept) and without the smoothing, to show what each gains.

Smoothness of the results, with and without the smoothing (on the first --quality-pairs pairs):
roughness of the transferred displacement field (per vertex, the length of its umbrella Laplacian,
mm; 95th and 99th percentile per expression, averaged) and the mesh quality of B's neutral plus it
(``facereg.registration.quality.mesh_quality``: fold-overs against the base triangles, local
fold-overs, normal jumps over 60 degrees),
against B's neutral itself. Then, when ../shared's menpo3d sample is there, the same figures for
the caricature of james against the template (factor 2, as in the demo), with and without smoothing.

Prints the Markdown tables (the first is what `facereg evaluate transfer DIR` prints) and writes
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
from facereg.animation.smoothing import displacement_roughness
from facereg.paths import cache_dir
from facereg.registration.dataset import open_registered
from facereg.registration.quality import mesh_quality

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


def _smoothness(vertices: np.ndarray, faces: np.ndarray, displacements: np.ndarray, topology) -> dict:
    """Roughness percentiles of the fields (mean over k) and mesh quality of vertices + each field.

    ``fold_overs`` counts fine triangles against their base triangle's fold reference (the registration's
    measure: standing lip triangles against their neighbours').
    """
    from facereg.registration.base import load_base
    from facereg.registration.quality import base_fold_mask

    base = load_base(topology.base_name)
    fields = displacements.reshape(-1, len(vertices), 3)
    rough = displacement_roughness(fields, faces)
    quality = [mesh_quality(vertices + d, faces, fold_mask=base_fold_mask(
        vertices + d, faces, topology.face_parent, base.triangles, topology.base_count,
        candidates=base.region_mask("lips"))) for d in fields]
    return {"roughness_p95_mm": float(np.percentile(rough, 95, axis=1).mean()),
            "roughness_p99_mm": float(np.percentile(rough, 99, axis=1).mean()),
            "fold_overs": float(np.mean([q["fold_overs"] for q in quality])),
            "local_flips": float(np.mean([q["local_flips"] for q in quality])),
            "normal_jumps": float(np.mean([q["normal_jumps"] for q in quality]))}


def transfer_smoothness(registered: Path, pairs: list, *, methods=("scaled", "deformation")) -> dict:
    """Per method and smoothing on/off: :func:`_smoothness` averaged over pairs; also the neutrals'."""
    from facereg.animation.person import NEUTRAL, dataset_status, person_from_dataset, person_motion
    from facereg.animation.transfer import DeformationTransfer, frame_mask, transfer_displacements

    dataset = open_registered(registered)
    faces = dataset.faces
    rows: dict[str, list] = {}
    for source, target in pairs:
        motion = person_motion(person_from_dataset(dataset, source))
        neutral = dataset.vertices(target, NEUTRAL)
        mask = frame_mask(motion, dataset_status(dataset, target, NEUTRAL))
        solver = DeformationTransfer(neutral, faces)
        rows.setdefault("target neutral", []).append(_smoothness(neutral, faces, np.zeros((1, *neutral.shape)),
                                                                      dataset.topology))
        for method in methods:
            for smooth in (False, True):
                moved = transfer_displacements(motion.neutral, motion.displacements, neutral, method=method,
                                               faces=faces, mask=mask, solver=solver, smooth=smooth)
                rows.setdefault(f"{method}{'' if smooth else ' unsmoothed'}", []).append(
                    _smoothness(neutral, faces, moved, dataset.topology))
    return {name: {key: round(float(np.mean([r[key] for r in values])), 4) for key in values[0]}
            for name, values in rows.items()}


def caricature_smoothness(factor: float = 2.0) -> dict | None:
    """james vs the template (demo step 4): smoothness of the caricature with and without smoothing."""
    from facereg.animation import exaggerate, mean_onto, reliable_vertices
    from facereg.datasets.sample import load_sample
    from facereg.errors import FaceRegError
    from facereg.registration import register

    try:
        sample = load_sample()
    except FaceRegError as exc:
        print(f"caricature figures skipped: {exc}")
        return None
    james = register(sample.james, sample.james_landmarks, base="ibug68", levels=4)
    template = register(sample.template, sample.template_landmarks, base="ibug68", levels=4)
    person, faces = james.vertices, james.faces
    mean = mean_onto(person, template.vertices)
    reliable = reliable_vertices(james.status, template.status)
    topology = james.topology
    out = {"james": _smoothness(person, faces, np.zeros((1, *person.shape)), topology),
           "template (mean)": _smoothness(mean, faces, np.zeros((1, *person.shape)), topology)}
    for smooth in (False, True):
        morph = exaggerate(person, mean, factor, faces=faces, reliable=reliable, smooth=smooth) - mean
        label = "" if smooth else " unsmoothed"
        out[f"caricature x{factor:g}{label}"] = _smoothness(mean, faces, morph, topology)
        out[f"morph weight 0.75{label}"] = _smoothness(mean, faces, 0.75 * morph, topology)
    return {name: {key: round(value, 4) for key, value in row.items()} for name, row in out.items()}


def _smoothness_table(rows: dict) -> str:
    lines = ["| field | roughness p95 / p99 (mm) | fold-overs | local fold-overs | normal jumps > 60 deg |",
             "|---|---:|---:|---:|---:|"]
    for name, row in rows.items():
        lines.append(f"| {name} | {row['roughness_p95_mm']:.3f} / {row['roughness_p99_mm']:.3f} | "
                     f"{row['fold_overs']:.1f} | {row['local_flips']:.1f} | {row['normal_jumps']:.1f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--registered", type=Path, default=None, help="registered-dataset folder to use")
    parser.add_argument("--subjects", type=int, default=4)
    parser.add_argument("--pairs", type=int, default=12, help="ordered pairs A -> B (4 people have 12)")
    parser.add_argument("--quality-pairs", type=int, default=4, help="pairs for the smoothness figures")
    parser.add_argument("--no-caricature", action="store_true", help="skip the james caricature figures")
    args = parser.parse_args()

    registered = args.registered or registered_database(args.subjects)
    runs = {}
    for name, fill, smooth in (("filled", True, True), ("unfilled", False, True), ("unsmoothed", True, False)):
        start = time.perf_counter()
        evaluation = evaluate_transfer(registered, max_pairs=args.pairs, fill=fill, smooth=smooth)
        seconds = time.perf_counter() - start
        runs[name] = (evaluation, seconds)
    evaluation, seconds = runs["filled"]
    print(evaluation.markdown())
    unfilled = runs["unfilled"][0].summary()
    print("Without filling the source's displacements at vertices off the scan (OUTSIDE):\n")
    print("| method | mean error | 95th percentile |\n|---|---:|---:|")
    for method, (mean, p95) in unfilled.items():
        print(f"| {method} | {mean:.3f} | {p95:.3f} |")
    unsmoothed = runs["unsmoothed"][0].summary()
    print("\nWith and without the crease-aware smoothing of the transferred displacements (filled):\n")
    print("| method | mean error | 95th percentile | unsmoothed mean | unsmoothed 95th |\n|---|---:|---:|---:|---:|")
    for method, (mean, p95) in evaluation.summary().items():
        print(f"| {method} | {mean:.3f} | {p95:.3f} | {unsmoothed[method][0]:.3f} | {unsmoothed[method][1]:.3f} |")
    smoothness = transfer_smoothness(registered, evaluation.pairs[:max(1, args.quality_pairs)])
    print(f"\nSmoothness of the transferred expressions ({min(len(evaluation.pairs), args.quality_pairs)} pairs, "
          "mean per expression):\n")
    print(_smoothness_table(smoothness))
    caricature = None if args.no_caricature else caricature_smoothness()
    if caricature is not None:
        print("Caricature of james against the template (x2; the morph from the template, weight 0.75):\n")
        print(_smoothness_table(caricature))

    def summary(ev):
        return {method: {"mean_mm": round(mean, 4), "p95_mm": round(p95, 4)} for method, (mean, p95) in
                ev.summary().items()}

    records = evaluation.records
    result = {
        "benchmark": "evaluate_transfer", "registered": str(registered), "pairs": [list(p) for p in evaluation.pairs],
        "expressions": list(dict.fromkeys(r.expression for r in records)),
        "summary": summary(evaluation), "summary_without_fill": summary(runs["unfilled"][0]),
        "summary_without_smoothing": summary(runs["unsmoothed"][0]),
        "smoothness": smoothness, "caricature_james_smoothness": caricature,
        "by_expression": {e: {m: {"mean_mm": round(float(np.mean([r.mean_mm for r in records
                                                                     if r.expression == e and r.method == m])), 4),
                                  "p95_mm": round(float(np.mean([r.p95_mm for r in records
                                                                 if r.expression == e and r.method == m])), 4)}
                              for m in summary(evaluation)}
                          for e in dict.fromkeys(r.expression for r in records)},
        "vertex_count": int(open_registered(registered).manifest["vertex_count"]),
        "compared_vertices_mean": round(float(np.mean([r.vertex_count for r in records])), 1),
        "seconds": round(seconds, 2), "seconds_without_fill": round(runs["unfilled"][1], 2),
        "seconds_without_smoothing": round(runs["unsmoothed"][1], 2),
        "load_average": [round(x, 2) for x in os.getloadavg()], "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=1) + "\n")
    print(f"\nwrote {RESULTS} ({seconds:.1f} s per evaluation)")


if __name__ == "__main__":
    main()
