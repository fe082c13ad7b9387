"""The 210-scan synthetic database landmarked and registered by `facereg batch` with 2 workers (issue 16).

The database is `facereg data synth` with its defaults (30 people x 7 expressions, seed 0, the
widened framings face / head / shoulders / profile, a quarter geometry-only), made once in
``<cache>/bench/synth210``. The command is the one a user runs, end to end through the CLI:

    facereg batch DB --out OUT --landmarks auto --workers 2

(automatic landmarks from the first neutral scan's own landmark file; textured OBJ, thumbnails,
manifest and report written). Measured: wall time, CPU time of the command and its workers, peak
RSS of the largest process, and the load average before and after; then, against the database's
ground truth, each registered scan's landmark error (mean over the landmarks visible to the
scanner, mm, and NME = that / the true outer-eye-corner distance), the catastrophic count (NME >
15 %), refusals, fold-overs and coverage per input framing. Writes bench/results/batch210.json.

    PYTHONPATH=src .venv/bin/python bench/batch210.py [--keep DIR] [--results FILE]

``--keep DIR`` leaves the batch's output (registered scans, landmarks, report) in DIR (it must not
exist) instead of deleting it; ``--results FILE`` writes the figures there instead.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RESULTS = Path(__file__).resolve().parent / "results" / "batch210.json"
TARGET_S = 300.0


def database() -> Path:
    from facereg.paths import cache_dir

    root = cache_dir() / "bench" / "synth210"
    if not (root / "manifest.json").is_file():
        subprocess.run([str(Path(sys.executable).with_name("facereg")), "data", "synth", "--out", str(root),
                        "--no-progress"], check=True)
    return root


def evaluate(db: Path, out: Path) -> dict:
    from facereg.io.landmarks import read_landmarks

    report = json.loads((out / "report.json").read_text())
    scans = {(s["subject"], s["expression"]): s for s in json.loads((db / "manifest.json").read_text())["scans"]}
    rows = []
    for record in report["records"]:
        scan = scans[record["person"], record["expression"]]
        row = {"scan": f"{record['person']}/{record['expression']}", "framing": scan["framing"],
               "textured": scan["textured"], "status": record["status"]}
        if record["status"] == "ok":
            truth = read_landmarks(db / record["person"] / f"{record['expression']}.landmarks.json", unit="mm")
            found = read_landmarks(out / record["person"] / f"{record['expression']}.landmarks.json", unit="mm")
            seen = np.asarray(truth.extras.get("visible", np.ones(len(truth.names), bool)), dtype=bool)
            error = np.linalg.norm(found.positions - truth.positions, axis=1)[seen]
            eyes = np.linalg.norm(truth.positions[36] - truth.positions[45])
            row.update(error_mm=round(float(error.mean()), 3), nme_pct=round(float(100 * error.mean() / eyes), 3),
                       fold_overs=record["fold_count"], coverage=record["coverage"])
        rows.append(row)

    def summary(subset: list[dict]) -> dict:
        ok = [r for r in subset if r["status"] == "ok"]
        return {"scans": len(subset), "registered": len(ok), "refused": sum(r["status"] == "refused" for r in subset),
                "failed": sum(r["status"] in ("failed", "error") for r in subset),
                "catastrophic": sum(r["nme_pct"] > 15.0 for r in ok),
                "mean_error_mm": round(float(np.mean([r["error_mm"] for r in ok])), 3) if ok else None,
                "fold_overs_mean": round(float(np.mean([r["fold_overs"] for r in ok])), 1) if ok else None,
                "fold_overs_median": float(np.median([r["fold_overs"] for r in ok])) if ok else None,
                "fold_overs_max": int(max(r["fold_overs"] for r in ok)) if ok else None,
                "coverage_mean": round(float(np.mean([r["coverage"] for r in ok])), 4) if ok else None}

    return {"all": summary(rows), "by_framing": {f: summary([r for r in rows if r["framing"] == f])
                                                  for f in ("face", "head", "shoulders", "profile")},
            "scans_detail": rows}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", type=Path, help="keep the batch output in this (new) folder")
    parser.add_argument("--results", type=Path, default=RESULTS, help="where to write the figures")
    options = parser.parse_args()
    db = database()
    if options.keep is not None and options.keep.exists():
        raise SystemExit(f"{options.keep} exists")
    out = options.keep if options.keep is not None else Path(tempfile.mkdtemp(prefix="facereg-batch210-")) / "out"
    exe = str(Path(sys.executable).with_name("facereg"))
    argv = [exe, "batch", str(db), "--out", str(out), "--landmarks", "auto", "--workers", "2", "--quiet"]
    env = dict(os.environ)
    env.pop("PYTHONDONTWRITEBYTECODE", None)   # as an installed package runs
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    process = subprocess.Popen(argv, env=env)
    _, status, usage = os.wait4(process.pid, 0)
    wall = time.perf_counter() - started
    if os.waitstatus_to_exitcode(status) not in (0, 3):
        raise SystemExit(f"facereg batch exited {os.waitstatus_to_exitcode(status)}")
    result = {"command": " ".join(["facereg"] + argv[1:]), "wall_s": round(wall, 1), "target_s": TARGET_S,
              "cpu_s": round(usage.ru_utime + usage.ru_stime, 1), "peak_rss_mb": round(usage.ru_maxrss / 1024, 1),
              "load_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)], "cpu_count": os.cpu_count(),
              **evaluate(db, out)}
    if options.keep is None:
        shutil.rmtree(out.parent, ignore_errors=True)
    options.results.parent.mkdir(exist_ok=True)
    options.results.write_text(json.dumps(result, indent=1) + "\n")
    a = result["all"]
    print(f"210 scans, 2 workers: {result['wall_s']} s wall (target {TARGET_S:.0f} s), {result['cpu_s']} CPU s; "
          f"{a['registered']} registered, {a['refused']} refused, {a['failed']} failed; catastrophic {a['catastrophic']}; "
          f"mean error {a['mean_error_mm']} mm; load {result['load_1min']}")
    for framing, s in result["by_framing"].items():
        print(f"  {framing:9s} {s['registered']}/{s['scans']} registered, {s['refused']} refused, error "
              f"{s['mean_error_mm']} mm, fold-overs mean/median/max {s['fold_overs_mean']}/{s['fold_overs_median']}/"
              f"{s['fold_overs_max']}, coverage {s['coverage_mean']}")
    print(f"wrote {options.results}")


if __name__ == "__main__":
    main()
