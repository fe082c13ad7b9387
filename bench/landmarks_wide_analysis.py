"""Where the landmarking's mismatches on the widened database come from (issue 11 analysis).

Runs ``match_landmarks`` (as bench/landmarks_wide.py's ``ours``: implausible runs refused) on a
subset of the widened synthetic database and keeps per landmark: the final error, the error of the
deformed model's landmark (P0, before the structural matching), the run's ``visible`` flag and the
view angle at the true point (cosine between the input scan's normal there and the direction to
the virtual camera at the origin: small = at a silhouette / on the far side) and whether the
model's scanner saw the landmark (its ``visible`` flag). Writes a pickle
(``--out``) that ``--report`` turns into tables per landmark group, pose bin, view angle and
expression.

    PYTHONPATH=src python bench/landmarks_wide_analysis.py [DATASET] [--subjects N] [--pairs FILE.json]
        [--min-pose DEG] --out RUN.pkl
    PYTHONPATH=src python bench/landmarks_wide_analysis.py --report RUN.pkl [OTHER.pkl]
"""

from __future__ import annotations

import argparse
import json
import pickle
import sys
import time
from pathlib import Path

import numpy as np

from facereg.errors import FaceRegError, UntrustedResultError
from facereg.io import load_mesh
from facereg.io.landmarks import read_landmarks
from facereg.landmarks.evaluate import LANDMARK_GROUPS, MISMATCH_FRACTION_OF_IOD, POSE_BINS, rotation_angle_deg
from facereg.landmarks.match import match_landmarks, require_plausible
from facereg.paths import cache_dir


def jobs(dataset: Path, subjects: int | None):
    manifest = json.loads((dataset / "manifest.json").read_text())
    names, expressions = manifest["subjects"], manifest["expressions"]
    names = names[:subjects] if subjects else names
    out = [("II", e, (s, "neutral"), (s, e)) for s in names for e in expressions if e != "neutral"]
    out += [("III", e, (names[0], e), (s, e)) for e in expressions for s in names if s != names[0]]
    scans = {f"{s['subject']}/{s['expression']}": s for s in manifest["scans"]}
    return out, scans


def pose(dataset, key):
    with np.load(dataset / key[0] / f"{key[1]}.gt.npz") as d:
        return d["pose"][:3, :3]


def run(args):
    dataset = Path(args.dataset) if args.dataset else cache_dir() / "bench" / "landmarks_wide32"
    all_jobs, scans = jobs(dataset, args.subjects)
    keep = None
    if args.pairs:
        keep = {tuple(p) for p in json.loads(Path(args.pairs).read_text())}
    records = []
    for index, (protocol, expression, mk, ik) in enumerate(all_jobs):
        model_name, input_name = "/".join(mk), "/".join(ik)
        if keep is not None and (model_name, input_name) not in keep:
            continue
        diff = rotation_angle_deg(pose(dataset, mk), pose(dataset, ik))
        if diff < args.min_pose:
            continue
        if args.every > 1 and index % args.every:
            continue
        model = load_mesh(dataset / mk[0] / f"{mk[1]}.obj", unit="mm")
        model_lm = read_landmarks(dataset / mk[0] / f"{mk[1]}.landmarks.json", unit="mm")
        scan = load_mesh(dataset / ik[0] / f"{ik[1]}.obj", unit="mm")
        truth = read_landmarks(dataset / ik[0] / f"{ik[1]}.landmarks.json", unit="mm")
        seen = np.asarray(truth.extras.get("visible", np.ones(len(truth.names))), bool)
        closest = scan.kdtree.query(truth.positions)[1]
        to_camera = -truth.positions / np.linalg.norm(truth.positions, axis=1, keepdims=True)
        view_cos = np.einsum("kd,kd->k", scan.vertex_normals[closest], to_camera)
        if np.median(view_cos[seen]) < 0:
            view_cos = -view_cos
        rec = {"protocol": protocol, "expression": expression, "model": model_name, "input": input_name,
               "pose_difference_deg": diff, "input_framing": scans[input_name].get("framing"),
               "model_framing": scans[model_name].get("framing"),
               "textured": bool(scans[input_name].get("textured", True)), "truth_visible": seen,
               "view_cos": view_cos, "model_visible": np.asarray(model_lm.extras.get("visible", np.ones(68)), bool), "iod": float(np.linalg.norm(truth.positions[36] - truth.positions[45])),
               "names": list(truth.names)}
        start = time.perf_counter()
        try:
            result = require_plausible(match_landmarks(model, model_lm, scan))
            rec["status"] = "ok"
            found = result.landmarks.positions
            rec["errors"] = np.linalg.norm(found - truth.positions, axis=1)
            rec["p0_errors"] = np.linalg.norm(result.initial_positions - truth.positions, axis=1)
            rec["greedy_errors"] = np.linalg.norm(result.greedy_positions - truth.positions, axis=1)
            rec["found_visible"] = np.asarray(result.landmarks.extras["visible"], bool)
            rec["confidence"] = np.asarray(result.landmarks.extras["confidence"])
            rec["found"] = found
            rec["truth"] = truth.positions
        except UntrustedResultError as exc:
            rec["status"], rec["message"] = "refused", str(exc)
        except FaceRegError as exc:
            rec["status"], rec["message"] = "failed", str(exc)
        rec["seconds"] = time.perf_counter() - start
        records.append(rec)
        e = rec.get("errors")
        print(f"{len(records)} {protocol} {model_name}->{input_name} {diff:.0f} deg {rec['input_framing']} "
              f"{rec['status']} " + (f"{np.nanmean(np.where(seen, e, np.nan)):.2f} mm" if e is not None else ""),
              flush=True)
    Path(args.out).write_bytes(pickle.dumps(records))


GROUP_OF = np.empty(68, dtype=object)
for _g, _idx in LANDMARK_GROUPS.items():
    GROUP_OF[_idx] = _g


def table(records, key, field="errors"):
    """rows: key value -> (landmarks, mismatch %, mean mm)."""
    rows: dict = {}
    for r in records:
        if r["status"] != "ok":
            continue
        e = r[field]
        seen = r["truth_visible"]
        bad = e > MISMATCH_FRACTION_OF_IOD * r["iod"]
        for m in np.flatnonzero(seen):
            k = key(r, m)
            if k is None:
                continue
            row = rows.setdefault(k, [0, 0, 0.0])
            row[0] += 1
            row[1] += int(bad[m])
            row[2] += float(e[m])
    return rows


def print_table(title, rows, total_bad=None):
    print(f"\n{title}\n| | landmarks | mismatch % | mismatches | share of all mismatches % | mean mm |\n|---|---|---|---|---|---|")
    total_bad = total_bad or max(sum(v[1] for v in rows.values()), 1)
    for k in sorted(rows, key=str):
        n, b, s = rows[k]
        print(f"| {k} | {n} | {100 * b / n:.2f} | {b} | {100 * b / total_bad:.1f} | {s / n:.2f} |")


def pose_bin(d):
    for lo, hi in zip(POSE_BINS, POSE_BINS[1:]):
        if lo <= d < hi:
            return f"{lo:g}-{hi:g}"
    return "?"


def view_bin(c):
    return "cos<0.3" if c < 0.3 else "0.3-0.6" if c < 0.6 else ">=0.6"


def report(paths):
    for path in paths:
        records = pickle.loads(Path(path).read_bytes())
        ok = [r for r in records if r["status"] == "ok"]
        print(f"\n## {path}: {len(records)} pairs, {len(ok)} ok, "
              f"{sum(r['status'] == 'refused' for r in records)} refused, "
              f"{sum(r['status'] == 'failed' for r in records)} failed")
        allrows = table(records, lambda r, m: "all")
        total_bad = allrows["all"][1]
        print_table("all (final)", allrows)
        print_table("all, deformed model P0 (before matching)", table(records, lambda r, m: "all", "p0_errors"))
        print_table("per group", table(records, lambda r, m: GROUP_OF[m]), total_bad)
        print_table("per group, P0", table(records, lambda r, m: GROUP_OF[m], "p0_errors"))
        print_table("per pose bin", table(records, lambda r, m: pose_bin(r["pose_difference_deg"])), total_bad)
        print_table("per view angle at the truth", table(records, lambda r, m: view_bin(r["view_cos"][m])), total_bad)
        print_table("per group x view", table(records, lambda r, m: f"{GROUP_OF[m]} {view_bin(r['view_cos'][m])}"), total_bad)
        if "model_visible" in ok[0]:
            print_table("seen by the model's scanner (on its surface) or not",
                        table(records, lambda r, m: f"model saw it: {bool(r['model_visible'][m])}"), total_bad)
        print_table("per found-visible flag", table(records, lambda r, m: f"visible={bool(r['found_visible'][m])}"), total_bad)
        print_table("mouth per expression", table(records, lambda r, m: r["expression"] if GROUP_OF[m] == "mouth" else None), total_bad)
        print_table("per input framing", table(records, lambda r, m: r["input_framing"]), total_bad)
        print_table("per texture", table(records, lambda r, m: r["textured"]), total_bad)
        print_table("per protocol", table(records, lambda r, m: r["protocol"]), total_bad)
        rows = table(records, lambda r, m: m)
        worst = sorted(rows, key=lambda m: -rows[m][1])[:15]
        print_table("worst landmarks", {f"{m:02d} {ok[0]['names'][m]}": rows[m] for m in worst}, total_bad)
        per_pair = sorted(ok, key=lambda r: -int(((r["errors"] > 0.1 * r["iod"]) & r["truth_visible"]).sum()))[:12]
        print("\nworst pairs")
        for r in per_pair:
            bad = (r["errors"] > 0.1 * r["iod"]) & r["truth_visible"]
            print(f"  {r['protocol']} {r['model']}->{r['input']} {r['pose_difference_deg']:.0f} deg "
                  f"{r['model_framing']}->{r['input_framing']} tex={r['textured']} bad={bad.sum()} "
                  f"{[int(i) for i in np.flatnonzero(bad)]}")


def main():
    p = argparse.ArgumentParser()
    p.add_argument("dataset", nargs="?")
    p.add_argument("--subjects", type=int)
    p.add_argument("--pairs")
    p.add_argument("--min-pose", type=float, default=0.0)
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--out")
    p.add_argument("--report", nargs="+")
    args = p.parse_args()
    if args.report:
        report(args.report)
    else:
        run(args)


if __name__ == "__main__":
    sys.exit(main())
