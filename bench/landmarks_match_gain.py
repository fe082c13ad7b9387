"""What the structural matching does to the deformed model's landmarks, per landmark (issue 11).

Runs ``match_landmarks`` on the widened synthetic database (default the quick set, 4 people, 45
pairs) and on the two real cases (template -> james, james -> the MeshMonk demo face's 5 points)
and keeps per landmark: the deformed model's point P0 (``initial_positions``), the greedy
assignment, the final position, the truth, and the run's own cost E (its ``scoring``, the final
neighbours as context) at P0, at P0's nearest input vertex, at the truth's nearest vertex and at
the final point. ``--report`` prints, per landmark group x (textured pair or not) and per input
framing: the errors of P0, P0's nearest vertex, the greedy and the final positions, how often the
final point is P0's nearest vertex, and how often E is lower at P0's nearest vertex / at the truth
than at the final point (the cost misleads, or the search missed).

    PYTHONPATH=src python bench/landmarks_match_gain.py [--subjects N] [--limit N] [--option NAME=JSON ...] --out RUN.pkl
    PYTHONPATH=src python bench/landmarks_match_gain.py --report RUN.pkl

Measured in :mod:`facereg.landmarks.match` ("Refinement: the deformed model's own point").
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from facereg.io import load_mesh
from facereg.io.landmarks import read_landmarks
from facereg.landmarks.evaluate import DEMOFACE_IBUG, LANDMARK_GROUPS, MISMATCH_FRACTION_OF_IOD
from facereg.landmarks.match import match_landmarks
from facereg.paths import cache_dir, shared_dir

_TIE = 1e-6   # E at two points this close counts as equal (the same vertex, rounding)


def _record(result, truth, seen, scan) -> dict:
    final, p0 = result.landmarks.positions, result.initial_positions
    scoring = result.scoring
    rec = {"final": final, "p0": p0, "greedy": result.greedy_positions, "truth": truth, "seen": seen,
           "textured": scoring._color is not None, "confidence": np.asarray(result.landmarks.extras["confidence"]),
           "p0_vertex": scan.vertices[scan.kdtree.query(p0)[1]]}
    truth_vertex = scan.vertices[scan.kdtree.query(truth)[1]]
    for name, points in (("p0", p0), ("p0_vertex", rec["p0_vertex"]), ("truth_vertex", truth_vertex),
                         ("final", final)):
        rec[f"E_{name}"], rec[f"dA_{name}"], rec[f"dS_{name}"] = scoring.terms(points, context=final)
    return rec


def run(args) -> None:
    options = {k: json.loads(v) for k, v in (o.split("=", 1) for o in args.option)}
    records = []
    dataset = cache_dir() / "bench" / ("landmarks_wide32" if args.subjects else "landmarks_wide_quick")
    manifest = json.loads((dataset / "manifest.json").read_text())
    names, expressions = manifest["subjects"], manifest["expressions"]
    names = names[:args.subjects] if args.subjects else names
    info = {f"{s['subject']}/{s['expression']}": s for s in manifest["scans"]}
    jobs = [("II", e, (s, "neutral"), (s, e)) for s in names for e in expressions if e != "neutral"]
    jobs += [("III", e, (names[0], e), (s, e)) for e in expressions for s in names if s != names[0]]
    for protocol, expression, mk, ik in jobs[:args.limit]:
        model = load_mesh(dataset / mk[0] / f"{mk[1]}.obj", unit="mm")
        model_lm = read_landmarks(dataset / mk[0] / f"{mk[1]}.landmarks.json", unit="mm")
        scan = load_mesh(dataset / ik[0] / f"{ik[1]}.obj", unit="mm")
        truth = read_landmarks(dataset / ik[0] / f"{ik[1]}.landmarks.json", unit="mm")
        seen = np.asarray(truth.extras.get("visible", np.ones(len(truth.names))), bool)
        start = time.process_time()
        result = match_landmarks(model, model_lm, scan, **options)
        rec = {"case": "synthetic", "protocol": protocol, "expression": expression, "model": "/".join(mk),
               "input": "/".join(ik), "framing": info["/".join(ik)].get("framing"),
               "plausible": bool(result.plausibility.plausible), "cpu_s": time.process_time() - start,
               "iod": float(np.linalg.norm(truth.positions[36] - truth.positions[45]))}
        rec.update(_record(result, truth.positions, seen, scan))
        records.append(rec)
        print(len(records), protocol, rec["model"], "->", rec["input"], rec["framing"], rec["plausible"],
              f"{np.linalg.norm(rec['final'] - truth.positions, axis=1)[seen].mean():.2f} mm", flush=True)
    sample, demo = shared_dir() / "data" / "menpo3d-sample", shared_dir() / "data" / "meshmonk-demoface"
    template = load_mesh(sample / "template.ply")
    template_lm = read_landmarks(sample / "template.ljson", unit="um")
    james = load_mesh(sample / "james.obj")
    james_lm = read_landmarks(sample / "james.ljson", unit="mm")
    on_james = james.closest_points(james_lm.positions).points
    result = match_landmarks(template, template_lm, james, **options)
    records.append({"case": "template->james", "plausible": bool(result.plausibility.plausible), "iod": np.nan,
                    **_record(result, on_james, np.ones(68, bool), james)})
    demo_mesh = load_mesh(demo / "DemoFace_10K.obj", unit="mm")
    demo_points = np.loadtxt(demo / "DemoFaceLandmarks.csv", delimiter=",")
    result = match_landmarks(james, dataclasses.replace(james_lm, positions=on_james, vertex_index=None),
                             demo_mesh, **options)
    seen = np.zeros(68, bool)
    seen[list(DEMOFACE_IBUG)] = True
    truth = result.landmarks.positions.copy()   # (unseen rows: not counted)
    truth[list(DEMOFACE_IBUG)] = demo_points
    records.append({"case": "james->demo face", "plausible": bool(result.plausibility.plausible), "iod": np.nan,
                    **_record(result, truth, seen, demo_mesh)})
    Path(args.out).write_bytes(pickle.dumps(records))
    print(f"wrote {args.out}")


def report(path) -> None:
    group_of = np.empty(68, dtype=object)
    for group, index in LANDMARK_GROUPS.items():
        group_of[index] = group
    records = pickle.loads(Path(path).read_bytes())
    rows: dict = {}
    for r in records:
        if not r["plausible"]:
            continue
        errors = {k: np.linalg.norm(r[k] - r["truth"], axis=1) for k in ("p0", "p0_vertex", "greedy", "final")}
        on_p0_vertex = np.linalg.norm(r["final"] - r["p0_vertex"], axis=1) < _TIE
        p0_vertex_lower = r["E_p0_vertex"] < r["E_final"] - _TIE
        truth_lower = r["E_truth_vertex"] < r["E_final"] - _TIE
        for m in np.flatnonzero(r["seen"]):
            keys = [r["case"]] if r["case"] != "synthetic" else [
                "synthetic all", f"synthetic {group_of[m]} textured={r['textured']}", f"synthetic framing={r['framing']}"]
            mismatch = bool(errors["final"][m] > MISMATCH_FRACTION_OF_IOD * r["iod"]) if r["case"] == "synthetic" else False
            for key in keys:
                rows.setdefault(key, []).append(
                    [errors[k][m] for k in ("p0", "p0_vertex", "greedy", "final")]
                    + [on_p0_vertex[m], p0_vertex_lower[m], truth_lower[m], mismatch])
    print("| | points | P0 mm | P0's vertex mm | greedy mm | final mm | final = P0's vertex % | "
          "E lower at P0's vertex % | E lower at the truth % | mismatch % |\n|---|---|---|---|---|---|---|---|---|---|")
    for key in sorted(rows):
        a = np.asarray(rows[key], dtype=np.float64)
        mean = a.mean(axis=0)
        print(f"| {key} | {len(a)} | " + " | ".join(f"{v:.3f}" for v in mean[:4]) + " | "
              + " | ".join(f"{100 * v:.1f}" for v in mean[4:]) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--subjects", type=int, default=None, help="the first N people of the 32-person database "
                        "(default: the quick set)")
    parser.add_argument("--limit", type=int, default=None, help="only the first N pairs")
    parser.add_argument("--option", action="append", default=[], metavar="NAME=JSON",
                        help="a match_landmarks keyword, e.g. keep_prior_point=false")
    parser.add_argument("--out")
    parser.add_argument("--report")
    args = parser.parse_args()
    if args.report:
        report(args.report)
    elif args.out:
        run(args)
    else:
        parser.error("give --out RUN.pkl or --report RUN.pkl")


if __name__ == "__main__":
    sys.exit(main())
