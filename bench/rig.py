"""Benchmark: the ARKit rig (facereg rig) against the true shapes of synthetic people, and its build time.

    PYTHONPATH=src .venv/bin/python bench/rig.py [--people 3] [--seed 0]

For each of --people synthetic people (facereg.datasets.rig_evaluate: ICT identities as in the
synthetic database, one pose per person, 0.1 mm depth noise, no holes) the neutral and each of the 51
ARKit shapes ICT has are scanned and registered with ground-truth landmarks (ibug68 base, 4 levels);
the rig is built on the registered neutral alone and every shape is compared with the registered
shape scan on the shape's region: rig error, no-motion error, their ratio (target <= 0.5 for every
shape), the error against the exact motion of the same surface points, the registered truth's own
distance from that exact motion (the ratio the exact motion itself would score: where it is over 0.5
the target is out of reach of the true motion), the distance to the shape's scan surface (blind to
sliding along it), and two peers measured on
the same scans (ICT's displacements rotated, and rotated and size-scaled). Also the rig build time
(wall and CPU; target <= 10 s for 52 shapes) and the lid gap at eyeBlink = 1 on each person.

Prints the Markdown table (what `facereg evaluate rig` prints) and writes bench/results/rig.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results" / "rig.json"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--people", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    from facereg.datasets.rig_evaluate import evaluate_rig

    started = time.perf_counter()
    evaluation = evaluate_rig(people=args.people, seed=args.seed,
                              progress=lambda done, total: print(f"\r{done}/{total} scans", end="", file=sys.stderr))
    seconds = time.perf_counter() - started
    print(file=sys.stderr)
    print(evaluation.markdown())
    summary = evaluation.summary()
    print(f"\nrig error / no-motion error: max {summary['max_ratio']:.2f} ({summary['worst_shape']}), against the "
          f"exact motion max {summary['max_exact_ratio']:.2f} ({summary['worst_exact_shape']}), mean "
          f"{summary['mean_exact_mm']:.2f} mm; the exact motion itself over half against the registered truth on "
          f"{', '.join(summary['shapes_whose_exact_motion_is_over_half']) or 'no shape'}; against the scan surface "
          f"max {summary['max_surface_ratio']:.2f} ({summary['worst_surface_shape']}); "
          f"mean rig {summary['mean_transfer_mm']:.2f} mm vs plain {summary['mean_plain_mm']:.2f} mm, "
          f"scaled {summary['mean_scaled_mm']:.2f} mm (rig / plain = "
          f"{summary['mean_transfer_mm'] / summary['mean_plain_mm']:.2f}); rig build "
          f"{', '.join(f'{s:.1f}' for s in summary['rig_seconds'])} s wall, "
          f"{', '.join(f'{s:.1f}' for s in summary['rig_cpu_seconds'])} s CPU (load {os.getloadavg()[0]:.1f})")
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).parent, check=False).stdout.strip()
    except OSError:
        commit = ""
    result = {"benchmark": "rig", "commit": commit, "people": args.people, "seed": args.seed,
              "summary": summary, "per_shape": {k: {m: round(v, 4) for m, v in row.items()}
                                                for k, row in evaluation.per_shape().items()},
              "per_person": evaluation.people, "seconds": round(seconds, 1),
              "load_average": [round(x, 2) for x in os.getloadavg()], "cpus": os.cpu_count(),
              "python": platform.python_version()}
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    RESULTS.write_text(json.dumps(result, indent=1, default=float) + "\n")
    print(f"\nwrote {RESULTS} ({seconds:.0f} s)")


if __name__ == "__main__":
    main()
