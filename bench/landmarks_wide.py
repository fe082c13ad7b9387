"""Landmarking on scans like real ones: the widened synthetic database and two real cases, one run.

The widened database (facereg.datasets.synth.WIDE: framings face / head with hair, ears and neck /
head and shoulders with a clothed torso and silhouette spikes / profile 45-70 deg yaw, per-scan
poses yaw +-35, pitch +-17.5, roll +-17.5 deg, a quarter of the scans geometry-only, depth noise
and holes) is run through protocols II and III. Per run: NME = mean error over the visible
landmarks / the true outer-eye-corner distance (iBUG 36-45); a run is **catastrophic** when NME >
15 % (silently wrong: the points sit on the wrong part of the head), **refused** when the landmarker
raised facereg.errors.UntrustedResultError (honest), **failed** on another FaceRegError or any
other exception (then also counted as **crashed**: a bug in the landmarker, or a peer library's
internal error; the messages are in the JSON). Reported next to the mismatch rate and the mean error, over all pairs,
per input framing, per pose-difference bin (angle of the model -> input relative head rotation) and
textured vs untextured input.

Methods, all measured in this run:
  ours           facereg.landmarks.match.match_landmarks (whatever it is on this branch)
  snap           similarity ICP (facereg.landmarks.align.align_model) and snap to the closest input
                 point (bench/landmarks.py peer_snap), on every pair
  nricp_amberg,  trimesh.registration non-rigid ICP of the model's face crop (decimated to ~3k
  nricp_sumner   vertices) from the same similarity start, landmarks carried by barycentric
                 transfer; slow, so on `--peer-pairs` pairs spread over the job list
  ours_dlib      real cases only: `--detector dlib` (the structural result fused with dlib's 2-D
                 iBUG-68 detector on renders, calibrated on the model; when facereg[detector] is
                 installed); ours_dlib_ibug: `--detector dlib-ibug` (towards its iBUG convention)
  meshmonk       meshmonk.pyramid_register (rigid + visco-elastic pyramid, its defaults) of the same
                 crop from the same start, the same transfer; same subset

Real cases: template.ply -> james.obj (menpo3d sample, james's own 68 landmarks) and james.obj ->
the MeshMonk demo face (head, neck and shoulders in a shirt, geometry only; 5 points = iBUG 39, 42,
30, 48, 54), errors per landmark group (jaw 0-16, brows 17-26, nose 27-35, eyes 36-47, mouth 48-67).

    PYTHONPATH=src python bench/landmarks_wide.py [DATASET_DIR] [--quick] [--subjects N] [--peer-pairs N]
        [--no-peers] [--no-real | --real-only] [--rerun-bad EARLIER.json] [--results OUT.json]
        [--detector none|auto|dlib|dlib-ibug]

`--detector` is the "ours" method's (match_landmarks' detector; default none); `--no-peers` also
leaves the peers out of the real cases.

Without DATASET_DIR the database is made in the cache when missing: 32 people x 7 expressions (409
pairs: 192 of II, 217 of III), seed 0; ``--quick`` uses 4 people (45 pairs) and 4 peer pairs (one per input framing).
Writes bench/results/landmarks_wide.json (landmarks_wide_quick.json with --quick).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

from landmarks import crop_source, peer_snap, transfer_landmarks  # noqa: E402  (bench/landmarks.py)

from facereg.errors import FaceRegError, UntrustedResultError  # noqa: E402
from facereg.io import load_mesh  # noqa: E402
from facereg.io.landmarks import read_landmarks  # noqa: E402
from facereg.landmarks.evaluate import (breakdown, breakdown_markdown, evaluate_real_case,  # noqa: E402
                                        five_point_errors, run_protocols)
from facereg.landmarks.match import match_landmarks, require_plausible  # noqa: E402
from facereg.landmarks.detect2d import require_detector  # noqa: E402
from facereg.paths import cache_dir, shared_dir  # noqa: E402

RESULTS = Path(__file__).parent / "results"


class PeerFailed(FaceRegError):
    """A peer library raised (counted as a failed run)."""


#: `--detector` of the bench's "ours" (match_landmarks' default "none" unless given).
OURS_DETECTOR = ["none"]


def ours(model_mesh, model_lm, input_mesh):
    # As `facereg landmark` does: an implausible face is refused (exit 3), not returned.
    return require_plausible(match_landmarks(model_mesh, model_lm, input_mesh,
                                             detector=OURS_DETECTOR[0])).landmarks.positions


def ours_dlib(model_mesh, model_lm, input_mesh):
    # `facereg landmark --detector dlib`: the structural result fused with dlib's 2-D iBUG-68
    # detector calibrated on the model (the landmarks keep the model's convention).
    return require_plausible(match_landmarks(model_mesh, model_lm, input_mesh, detector="dlib")).landmarks.positions


def ours_dlib_ibug(model_mesh, model_lm, input_mesh):
    # `facereg landmark --detector dlib-ibug`: fused towards the detector's iBUG 300-W convention.
    return require_plausible(match_landmarks(model_mesh, model_lm, input_mesh,
                                             detector="dlib-ibug")).landmarks.positions


def _real_methods(*, peers: bool = True) -> dict:
    real = {"ours": _guarded(ours)}
    if peers:
        real |= {"snap": _guarded(_snap), "nricp_amberg": _guarded(nricp("amberg")),
                 "nricp_sumner": _guarded(nricp("sumner"))}
        if meshmonk_status().startswith("meshmonk"):
            real["meshmonk"] = _guarded(peer_meshmonk)
    if _detector_installed():
        real["ours_dlib"] = _guarded(ours_dlib)
        real["ours_dlib_ibug"] = _guarded(ours_dlib_ibug)
    return real


def _detector_installed() -> bool:
    try:
        require_detector()
    except FaceRegError:
        return False
    return True


def _snap(model_mesh, model_lm, input_mesh):
    return peer_snap(model_mesh, model_lm, input_mesh)


def nricp(kind: str, *, target_vertices: int = 3000):
    def method(model_mesh, model_lm, input_mesh):
        import trimesh
        from trimesh.registration import nricp_amberg, nricp_sumner

        source, face_index, bary = crop_source(model_mesh, model_lm, input_mesh, target_vertices)
        target = trimesh.Trimesh(input_mesh.vertices, input_mesh.faces, process=False)
        try:
            if kind == "amberg":
                fitted = nricp_amberg(source, target, distance_threshold=10.0)
            else:
                fitted = nricp_sumner(source, target, distance_threshold=10.0)
        except (RuntimeError, ValueError, np.linalg.LinAlgError) as exc:   # its solver fails on some crops
            raise PeerFailed(f"nricp_{kind}: {exc}") from None
        return transfer_landmarks(input_mesh, fitted, source, face_index, bary)
    return method


def peer_meshmonk(model_mesh, model_lm, input_mesh, *, target_vertices: int = 3000):
    import meshmonk
    import trimesh

    source, face_index, bary = crop_source(model_mesh, model_lm, input_mesh, target_vertices)
    target = trimesh.Trimesh(input_mesh.vertices, input_mesh.faces, process=False)
    try:
        result = meshmonk.pyramid_register(floating=source, target=target, rigid_params={})
    except meshmonk.MeshMonkError as exc:
        raise PeerFailed(f"meshmonk: {exc}") from None
    return transfer_landmarks(input_mesh, np.asarray(result.aligned_features)[:, :3], source, face_index, bary)


def meshmonk_status() -> str:
    try:
        import meshmonk
    except ImportError as exc:
        return f"not installed ({exc}); pip install meshmonk"
    return f"meshmonk {getattr(meshmonk, '__version__', None) or meshmonk.version()}"


def _pair_record(r):
    return {"protocol": r.protocol, "model": r.model, "input": r.input, "status": r.status,
            "nme_pct": None if not np.isfinite(r.nme) else round(100 * r.nme, 2),
            "catastrophic": bool(r.catastrophic), "model_framing": r.model_framing,
            "input_framing": r.input_framing, "input_textured": r.input_textured,
            "pose_difference_deg": round(r.pose_difference_deg, 1), "seconds": round(r.seconds, 2),
            **({"message": r.message} if r.message else {})}


def _method_report(results):
    seconds = [r.seconds for r in results]
    crashes = [r for r in results if r.message.startswith("crash:")]
    return {**breakdown(results), "seconds_mean": float(np.mean(seconds)), "seconds_max": float(np.max(seconds)),
            "crashed_pct": 100.0 * len(crashes) / max(len(results), 1),
            "crash_messages": sorted({r.message[:160] for r in crashes}),
            "pairs_detail": [_pair_record(r) for r in results]}


def _guarded(method):
    """Other exceptions than FaceRegError count as failed runs with a "crash:" message (for ours a
    bug to fix, for a peer its library's internal error), so one pair cannot stop the benchmark."""
    def run(*args):
        try:
            return method(*args)
        except FaceRegError:
            raise
        except Exception as exc:   # noqa: BLE001
            raise PeerFailed(f"crash: {type(exc).__name__}: {exc}") from None
    return run


def _progress(name):
    count = [0]

    def report(result):
        count[0] += 1
        if count[0] % 25 == 0:
            print(f"  {name}: {count[0]} pairs", flush=True)
    return report


def real_cases(methods: dict) -> dict:
    out = {}
    sample = shared_dir() / "data" / "menpo3d-sample"
    demo = shared_dir() / "data" / "meshmonk-demoface"
    if not sample.is_dir():
        return {"skipped": f"{sample} missing"}
    template = load_mesh(sample / "template.ply")
    template_lm = read_landmarks(sample / "template.ljson", unit="um")
    james = load_mesh(sample / "james.obj")
    james_lm = read_landmarks(sample / "james.ljson", unit="mm")
    demo_mesh = load_mesh(demo / "DemoFace_10K.obj", unit="mm") if demo.is_dir() else None
    demo_points = np.loadtxt(demo / "DemoFaceLandmarks.csv", delimiter=",") if demo.is_dir() else None
    james_on = james.closest_points(james_lm.positions).points
    james_model_lm = dataclasses.replace(james_lm, positions=james_on, vertex_index=None)
    for name, method in methods.items():
        entry = {}
        try:
            report = evaluate_real_case(template, template_lm, james, james_lm, matcher=method)
            entry["template_to_james"] = {k: v for k, v in report.items()
                                          if k not in ("positions_mm", "model", "input", "per_landmark_error_mm")}
        except UntrustedResultError as exc:
            entry["template_to_james"] = {"status": "refused", "message": str(exc)}
        except FaceRegError as exc:
            entry["template_to_james"] = {"status": "failed", "message": str(exc)}
        if demo_mesh is not None:
            start = time.perf_counter()
            try:
                found = method(james, james_model_lm, demo_mesh)
                entry["james_to_demoface"] = {**five_point_errors(found, demo_points),
                                              "seconds": time.perf_counter() - start}
            except UntrustedResultError as exc:
                entry["james_to_demoface"] = {"status": "refused", "message": str(exc)}
            except FaceRegError as exc:
                entry["james_to_demoface"] = {"status": "failed", "message": str(exc)}
        out[name] = entry
        t = entry.get("template_to_james", {})
        d = entry.get("james_to_demoface", {})
        print(f"real cases, {name}: template -> james "
              + (f"{t['mean_error_mm']:.2f} mm (inner 51 {t['inner51_mean_error_mm']:.2f}), groups "
                 f"{t['group_mean_error_mm']}" if "mean_error_mm" in t else t.get("status", "?"))
              + "; james -> demo face "
              + (f"{d['mean_error_mm']:.1f} mm, groups {d['group_mean_error_mm']}" if "mean_error_mm" in d
                 else d.get("status", "?")), flush=True)
    return out


def _default_dataset(quick: bool) -> Path:
    return cache_dir() / "bench" / ("landmarks_wide_quick" if quick else "landmarks_wide32")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("dataset", nargs="?", default=None, help="widened synthetic database (default: made "
                        "in the cache when missing, 32 people, or 4 with --quick)")
    parser.add_argument("--quick", action="store_true", help="4 people (45 pairs), 4 peer pairs")
    parser.add_argument("--subjects", type=int, default=None, help="use only the first N people")
    parser.add_argument("--peer-pairs", type=int, default=None, help="pairs for nricp / meshmonk (default 24, quick 4; spread over the input framings)")
    parser.add_argument("--rerun-bad", type=Path, default=None, metavar="RESULTS.json",
                        help="only the pairs that an earlier run (its 'ours' pairs) got catastrophic, refused or failed")
    parser.add_argument("--no-peers", action="store_true", help="skip nricp and meshmonk")
    parser.add_argument("--no-real", action="store_true", help="skip the real cases")
    parser.add_argument("--results", type=Path, default=None, help="JSON to write (default "
                        "bench/results/landmarks_wide.json, _quick.json with --quick)")
    parser.add_argument("--real-only", action="store_true", help="only the real cases (writes "
                        "bench/results/landmarks_real.json unless --results)")
    parser.add_argument("--detector", default="none", choices=("none", "auto", "dlib", "dlib-ibug"),
                        help="the 2-D detector of the 'ours' method (default none: match_landmarks' default)")
    args = parser.parse_args()
    OURS_DETECTOR[0] = args.detector
    if args.real_only:
        path = args.results or RESULTS / "landmarks_real.json"
        path.write_text(json.dumps({"real_cases": real_cases(_real_methods(peers=not args.no_peers))}, indent=1) + "\n",
                        encoding="utf-8")
        print(f"wrote {path}")
        return
    dataset = Path(args.dataset) if args.dataset else _default_dataset(args.quick)
    if args.dataset is None and not (dataset / "manifest.json").is_file():
        from facereg.datasets.synth import WIDE, synthesize_dataset

        synthesize_dataset(dataset, subjects=4 if args.quick else 32, seed=0, workers=1, progress=True,
                           preview=False, **WIDE)
    peer_pairs = args.peer_pairs if args.peer_pairs is not None else (4 if args.quick else 24)
    manifest = json.loads((dataset / "manifest.json").read_text(encoding="utf-8"))
    report = {"dataset": str(dataset), "subjects": args.subjects, "ours_detector": args.detector, "seed": manifest.get("seed"), "parameters": manifest.get("parameters"),
              "catastrophic_definition": "NME > 15 %, NME = mean error over visible landmarks / true outer "
                                         "eye-corner distance (iBUG 36-45)",
              "vertices": {f: [int(np.min(v)), int(np.median(v)), int(np.max(v))] for f, v in
                           _by_framing(manifest).items()}}
    methods = {"ours": _guarded(ours), "snap": _guarded(_snap)}
    select = None
    if args.rerun_bad is not None:
        earlier = json.loads(args.rerun_bad.read_text(encoding="utf-8"))["ours"]["pairs_detail"]
        bad = {(p["model"], p["input"]) for p in earlier if p["catastrophic"] or p["status"] != "ok"}
        report["rerun_bad"] = {"from": str(args.rerun_bad), "pairs": len(bad)}

        def select(index, protocol, model, scan):
            return (model, scan) in bad
    full = {}
    for name, method in methods.items():
        start = time.perf_counter()
        results = run_protocols(dataset, matcher=method, subjects=args.subjects, progress=_progress(name),
                                select=select)
        full[name] = results
        report[name] = _method_report(results)
        a = report[name]["all"]
        print(f"{name}: {a['pairs']} pairs, catastrophic {a['catastrophic_pct']:.1f} %, refused "
              f"{a['refused_pct']:.1f} %, failed {a['failed_pct']:.1f} %, mismatch {a['mismatch_pct']:.2f} %, "
              f"mean {a['mean_error_mm']:.2f} mm, {report[name]['seconds_mean']:.2f} s/pair "
              f"({time.perf_counter() - start:.0f} s), crashed {report[name]['crashed_pct']:.1f} %", flush=True)
        print(breakdown_markdown(report[name]), flush=True)
    if not args.no_peers and peer_pairs > 0 and select is None:   # (peer pairs index the full job list)
        # spread over the input framings (equal shares), evenly over the job list within each
        by_framing: dict = {}
        for index, r in enumerate(full["ours"]):
            by_framing.setdefault(r.input_framing, []).append(index)
        share = -(-peer_pairs // len(by_framing))
        chosen = []
        for indices in by_framing.values():
            take = min(share, len(indices))
            chosen += [indices[int(k)] for k in np.linspace(0, len(indices) - 1, take).round()]
        subset = {"pairs": sorted(set(chosen))[:peer_pairs]}
        keep = set(subset["pairs"])
        peers = {"nricp_amberg": _guarded(nricp("amberg")), "nricp_sumner": _guarded(nricp("sumner"))}
        status = meshmonk_status()
        report["meshmonk_status"] = status
        if status.startswith("meshmonk"):
            peers["meshmonk"] = _guarded(peer_meshmonk)
        for name in ("ours", "snap"):   # the same runs as above, not run again
            subset[name] = _method_report([full[name][i] for i in sorted(keep)])
        for name, method in peers.items():
            results = run_protocols(dataset, matcher=method, subjects=args.subjects,
                                    select=lambda index, *_: index in keep)
            subset[name] = _method_report(results)
        for name in subset:
            if name == "pairs":
                continue
            a = subset[name]["all"]
            print(f"peer subset ({len(keep)} pairs) {name}: catastrophic {a['catastrophic_pct']:.1f} %, "
                  f"failed {a['failed_pct']:.1f} %, mismatch {a['mismatch_pct']:.2f} %, mean "
                  f"{a['mean_error_mm']:.2f} mm, {subset[name]['seconds_mean']:.1f} s/pair", flush=True)
        report["peer_subset"] = subset
    ratios = {}
    o, s = report["ours"]["all"], report["snap"]["all"]
    ratios["snap/ours mean error"] = s["mean_error_mm"] / max(o["mean_error_mm"], 1e-9)
    ratios["snap/ours mismatch"] = s["mismatch_pct"] / max(o["mismatch_pct"], 1e-9)
    ratios["snap - ours catastrophic pct"] = s["catastrophic_pct"] - o["catastrophic_pct"]
    if "peer_subset" in report:
        base = report["peer_subset"]["ours"]["all"]
        for name, entry in report["peer_subset"].items():
            if name in ("pairs", "ours"):
                continue
            ratios[f"{name}/ours mean error (subset)"] = entry["all"]["mean_error_mm"] / max(base["mean_error_mm"], 1e-9)
            ratios[f"{name} - ours catastrophic pct (subset)"] = entry["all"]["catastrophic_pct"] - base["catastrophic_pct"]
    report["ratios"] = ratios
    print("ratios:", json.dumps({k: round(v, 2) for k, v in ratios.items()}), flush=True)
    if not args.no_real:
        report["real_cases"] = real_cases(_real_methods(peers=not args.no_peers))
    path = args.results or RESULTS / ("landmarks_wide_quick.json" if args.quick else "landmarks_wide.json")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {path}")


def _by_framing(manifest) -> dict:
    out: dict = {}
    for scan in manifest.get("scans", []):
        out.setdefault(scan.get("framing", "face"), []).append(scan["vertices"])
    return out


if __name__ == "__main__":
    main()
