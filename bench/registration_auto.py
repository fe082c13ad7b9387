"""Registration with automatic landmarks vs ground-truth landmarks, on one synthetic database.

    PYTHONPATH=src .venv/bin/python bench/registration_auto.py

Uses the 4-person x 7-expression database of bench/transfer.py (generated and registered with
ground-truth landmarks under $FACEREG_CACHE/bench/transfer/ when missing), registers it again with
automatic landmarks (`register-dataset --landmarks auto`: structural matching from the first
person's neutral), and evaluates both against the ground truth. Prints both tables and writes
bench/results/registration_auto.json.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from transfer import registered_database  # noqa: E402  (the same cached database)

from facereg.paths import cache_dir  # noqa: E402
from facereg.registration.dataset import register_dataset  # noqa: E402
from facereg.registration.evaluate import evaluate_registration, format_registration_report  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "registration_auto.json"


def main() -> None:
    truth_dir = registered_database(4)
    scans = truth_dir.parent / "scans"
    auto_dir = cache_dir() / "bench" / "registration_auto" / "registered"
    started = time.perf_counter()
    register_dataset(scans, auto_dir, landmarks="auto", base="ibug68", levels=4, workers=2)
    seconds = time.perf_counter() - started
    results = {"database": str(scans), "auto_seconds": seconds}
    for name, folder in (("truth", truth_dir), ("auto", auto_dir)):
        report = evaluate_registration(scans, folder)
        print(format_registration_report(report), "\n")
        results[name] = {kind: {k: report[kind][k] for k in ("pairs", "mean_mm", "median_mm", "p95_mm")}
                         | {"by_zone": report[kind].get("by_zone")} for kind in ("same_person", "across_people")}
        results[name]["correspondence_mean_mm"] = 0.5 * (report["same_person"]["mean_mm"]
                                                         + report["across_people"]["mean_mm"])
        results[name]["coverage"] = report["coverage"]
        results[name]["fold_overs"] = report["fold_overs"]["total"]
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps(results, indent=1, default=str) + "\n")
    print(f"auto landmarks + registration of {len(list(scans.glob('*/*.obj')))} scans in {seconds:.0f} s; "
          f"wrote {RESULTS}")


if __name__ == "__main__":
    main()
