"""Landmarking benchmark: structural matching vs two peers, accuracy and time, one run.

Peers a user could pick instead:
  (a) "snap": the model's landmarks moved by the same similarity pre-alignment
      (facereg.landmarks.align.align_model), each snapped to the closest input surface point;
  (b) "nricp": non-rigid ICP template fitting (trimesh.registration.nricp_amberg) of the model's
      face crop (decimated to ~3k vertices), started from the same pre-alignment, then landmark
      transfer through the barycentric position of each landmark in the crop.

Ablation: "ours_rigid" is the structural matcher on the similarity pre-alignment alone (deform=False,
no prior: the paper's literal pipeline); "deform_snap" is the non-rigid pre-alignment alone (its
deformed landmarks snapped to the input), i.e. ours without the structural stage.

Pairs: protocols II and III of the paper on a synthetic database (facereg.datasets.synth), plus the
real case template.ply -> james.obj. Writes bench/results/landmarks.json (per-cell tables beside
the paper, per-landmark mean errors, timings) and prints ratios.

    PYTHONPATH=src python bench/landmarks.py [DATASET_DIR] [--subjects N] [--nricp-pairs N] [--no-ablation]

Without DATASET_DIR the paper's 30-person database (210 scans, seed 0, the figures in the README) is made in the cache;
the matcher's parameters were tuned on another one (seed 1), see facereg/landmarks/match.py.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from facereg.geometry import transform_points
from facereg.io import load_mesh
from facereg.io.landmarks import read_landmarks
from facereg.landmarks.align import align_model, deform_model, landmark_sides
from facereg.landmarks.evaluate import (cell_statistics, markdown_table,
                                        evaluate_real_case, per_landmark_mean_errors, run_protocols,
                                        summary_table)
from facereg.landmarks.match import crop_mesh, match_landmarks
from facereg.paths import cache_dir, shared_dir

RESULTS = Path(__file__).parent / "results" / "landmarks.json"


def ours(model_mesh, model_lm, input_mesh):
    return match_landmarks(model_mesh, model_lm, input_mesh).landmarks.positions


def ours_rigid(model_mesh, model_lm, input_mesh):
    return match_landmarks(model_mesh, model_lm, input_mesh, deform=False, prior_weight=0.0, lam=0.25,
                           gate_radius_mm=12.0).landmarks.positions


def deform_snap(model_mesh, model_lm, input_mesh):
    alignment = align_model(model_mesh, model_lm, input_mesh)
    closest = model_mesh.closest_points(model_lm.positions)
    source = np.where((closest.distance_mm <= 2.0)[:, None], closest.points, model_lm.positions)
    field = deform_model(model_mesh, model_lm, input_mesh, alignment)
    moved = transform_points(source, alignment.matrix)
    sides = landmark_sides(model_lm.names, moved, field.seam)
    return input_mesh.closest_points(field.displace(moved, sides=sides)).points


def peer_snap(model_mesh, model_lm, input_mesh):
    alignment = align_model(model_mesh, model_lm, input_mesh)
    moved = transform_points(model_mesh.closest_points(model_lm.positions).points, alignment.matrix)
    return input_mesh.closest_points(moved).points


def crop_source(model_mesh, model_lm, input_mesh, target_vertices):
    """The model's face crop moved by the similarity start, decimated; the landmarks' triangles and
    barycentrics on it (the peers' common starting point)."""
    import trimesh
    from scipy.spatial import cKDTree

    alignment = align_model(model_mesh, model_lm, input_mesh)
    near = cKDTree(model_lm.positions).query(model_mesh.vertices)[0] <= 15.0
    crop, _ = crop_mesh(model_mesh, near)
    source = trimesh.Trimesh(transform_points(crop.vertices, alignment.matrix), crop.faces, process=True)
    source.update_faces(source.nondegenerate_faces())
    source.remove_unreferenced_vertices()
    if len(source.vertices) > target_vertices:
        try:
            source = source.simplify_quadric_decimation(face_count=2 * target_vertices)
        except Exception:   # no decimation backend: keep the full crop
            pass
    on = source.nearest.on_surface(transform_points(model_lm.positions, alignment.matrix))
    bary = trimesh.triangles.points_to_barycentric(source.triangles[on[2]], on[0])
    return source, on[2], bary


def transfer_landmarks(input_mesh, fitted_vertices, source, face_index, bary):
    """The landmarks carried by a fitted `source` (same faces), snapped onto the input."""
    corners = np.asarray(fitted_vertices)[source.faces[face_index]]
    return input_mesh.closest_points(np.einsum("kj,kjd->kd", bary, corners)).points


def peer_nricp(model_mesh, model_lm, input_mesh, *, target_vertices: int = 3000):
    import trimesh
    from trimesh.registration import nricp_amberg

    source, face_index, bary = crop_source(model_mesh, model_lm, input_mesh, target_vertices)
    target = trimesh.Trimesh(input_mesh.vertices, input_mesh.faces, process=False)
    fitted = nricp_amberg(source, target, distance_threshold=10.0)
    return transfer_landmarks(input_mesh, fitted, source, face_index, bary)


def _summary(results):
    table = summary_table(results)
    everything = cell_statistics(results) if results else {}
    out = {"cells": table, "overall": everything,
           "seconds_mean": float(np.mean([r.seconds for r in results])) if results else None,
           "seconds_max": float(np.max([r.seconds for r in results])) if results else None}
    if results:
        beaten = [c["mismatch_pct"] < c["paper_pct"] for cells in table.values() for c in cells.values()]
        out["cells_below_paper"] = f"{sum(beaten)}/{len(beaten)}"
        out["markdown"] = markdown_table(table)
        for protocol in ("II", "III"):
            chosen = [r for r in results if r.protocol == protocol]
            if chosen:
                mean = per_landmark_mean_errors(chosen)
                out[f"per_landmark_mean_error_mm_{protocol}"] = [round(float(v), 2) for v in mean]
    return out


def real_case():
    folder = shared_dir() / "data" / "menpo3d-sample"
    if not folder.is_dir():
        return None
    model = load_mesh(folder / "template.ply")
    model_lm = read_landmarks(folder / "template.ljson", unit="um")
    scan = load_mesh(folder / "james.obj")
    truth = read_landmarks(folder / "james.ljson", unit="mm")
    out = {}
    for name, method in (("ours", ours), ("ours_rigid", ours_rigid), ("deform_snap", deform_snap),
                         ("snap", peer_snap), ("nricp", peer_nricp)):
        report = evaluate_real_case(model, model_lm, scan, truth, matcher=method)
        out[name] = {k: v for k, v in report.items() if k not in ("positions_mm", "model", "input")}
        shown = {k: v for k, v in out[name].items() if k != "per_landmark_error_mm"}
        print(f"real case template -> james, {name}: {shown}")
    return out


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("dataset", nargs="?", default=str(cache_dir() / "bench" / "landmarks_synth30"),
                        help="synthetic database; the default is made when missing (30 people, seed 0: the paper's 210 scans)")
    parser.add_argument("--subjects", type=int, default=None)
    parser.add_argument("--nricp-pairs", type=int, default=4, help="nricp is slow: run it on this many pairs")
    parser.add_argument("--no-ablation", action="store_true", help="skip deform_snap on the database")
    parser.add_argument("--rigid-ablation", action="store_true", help="also run ours_rigid on the database (slow)")
    args = parser.parse_args()
    default = str(cache_dir() / "bench" / "landmarks_synth30")
    if args.dataset == default and not (Path(default) / "manifest.json").is_file():
        from facereg.datasets.synth import synthesize_dataset

        synthesize_dataset(default, subjects=30, seed=0, workers=2, progress=True, preview=False)
    report = {"dataset": args.dataset, "subjects": args.subjects}
    if (Path(args.dataset) / "manifest.json").is_file():
        manifest = json.loads((Path(args.dataset) / "manifest.json").read_text(encoding="utf-8"))
        report["seed"] = manifest.get("seed")
        methods = [("ours", ours), ("snap", peer_snap)]
        if not args.no_ablation:
            methods.append(("deform_snap", deform_snap))
        if args.rigid_ablation:
            methods.append(("ours_rigid", ours_rigid))
        for name, method in methods:
            results = run_protocols(args.dataset, matcher=method, subjects=args.subjects)
            report[name] = _summary(results)
            print(name, json.dumps(report[name]["overall"]), f"{report[name]['seconds_mean']:.2f} s/scan,",
                  "cells below the paper", report[name]["cells_below_paper"], flush=True)
        print(report["ours"]["markdown"])
        failures = []

        def nricp_or_nan(model_mesh, model_lm, input_mesh):
            if len(failures) >= 3 * args.nricp_pairs:
                return np.full((len(model_lm.names), 3), np.nan)
            try:
                return peer_nricp(model_mesh, model_lm, input_mesh)
            except (RuntimeError, ValueError) as exc:   # trimesh's solver can fail on a scan crop
                failures.append(f"{input_mesh.name}: {exc}")
                return np.full((len(model_lm.names), 3), np.nan)

        few = [r for r in run_protocols(args.dataset, matcher=nricp_or_nan, subjects=1, protocols=("II",))
               if np.isfinite(r.errors_mm).any()][: args.nricp_pairs]
        inputs = {r.input for r in few}
        same = [r for r in run_protocols(args.dataset, subjects=1, protocols=("II",)) if r.input in inputs]
        report["nricp_subset"] = {"nricp": _summary(few), "ours_same_pairs": _summary(same),
                                  "nricp_failures": failures}
        print("nricp subset", json.dumps(report["nricp_subset"]["nricp"]["overall"]),
              report["nricp_subset"]["nricp"]["seconds_mean"], "s/scan; ours on the same pairs",
              json.dumps(report["nricp_subset"]["ours_same_pairs"]["overall"]))
        o, s = report["ours"]["overall"], report["snap"]["overall"]
        print(f"ratios: snap/ours mean error {s['mean_error_mm'] / o['mean_error_mm']:.2f}, "
              f"snap/ours mismatch {s['mismatch_pct'] / max(o['mismatch_pct'], 1e-9):.2f}")
    else:
        print(f"no synthetic dataset at {args.dataset}: only the real case runs")
    report["real_case"] = real_case()
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
