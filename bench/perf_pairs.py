"""Before/after pairs of CLI commands: another checkout's code and this one, run alternately.

On a shared machine the load moves between runs; alternating the two versions command by command
(base, new, base, new, ...) gives each pair the same load. For each command and version: wall time
and CPU time (user + sys of the child) of every run, their medians, the child's peak RSS, and the
1-minute load average before each run. Children run with the bytecode cache on (as an installed
package has its ``.pyc`` files; see bench/perf.py) and one unmeasured run of each fills it.

Commands: ``--help``, ``mpeg4 info`` on a sample .fap, ``info``, ``register`` and ``landmark`` (model:
the menpo3d template, ``facereg data sample``, as in bench/perf.py) on the synthetic 90k-vertex (and,
with --sizes, 240k) scan of bench/perf.py; ``landmark`` runs with its default detector (``auto``) and
again as ``landmark-none`` with ``--detector none``. ``python -c pass`` is the floor. ``--only`` picks
commands by name prefix (e.g. ``--only landmark``). The unmeasured first run of each version also
fills its caches (the layout cache, the model cache of ``landmark``), as a user's second call finds
them.

    PYTHONPATH=src .venv/bin/python bench/perf_pairs.py --base /tmp/base/src [--repeat 5] [--sizes 90k]
        [--only landmark]

`--base` is the ``src`` folder of the code before the change (e.g. ``git archive HEAD~3 src``).
Writes bench/results/perf_pairs.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from perf import facereg_exe, run_child, scan_path  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results" / "perf_pairs.json"
SRC = Path(__file__).resolve().parents[1] / "src"
FAP = Path(__file__).resolve().parents[2] / "shared" / "data" / "mpeg4-fap-samples" / "vreng" / "joy.fap"


def commands(sizes: list[str], out: Path) -> dict[str, list[str]]:
    from facereg.datasets.sample import fetch_sample

    sample = fetch_sample()
    exe = facereg_exe()
    cases = {"python -c pass": [sys.executable, "-c", "pass"], "--help": exe + ["--help"]}
    if FAP.is_file():
        cases["mpeg4 info"] = exe + ["mpeg4", "info", str(FAP)]
    for size in sizes:
        scan = scan_path(size)
        landmarks = scan.with_suffix("").with_suffix(".landmarks.json")
        cases[f"info {size}"] = exe + ["info", str(scan)]
        cases[f"register {size}"] = exe + ["register", str(scan), str(landmarks), "-o", str(out / f"{size}.obj"),
                                           "--overwrite"]
        cases[f"landmark {size}"] = exe + ["landmark", str(scan), "--model", str(sample / "template.ply"),
                                           "--model-landmarks", str(sample / "template.ljson"),
                                           "-o", str(out / f"lm_{size}.json"), "--overwrite"]
        # the structural matching alone (what `landmark` cost before its default became --detector auto)
        cases[f"landmark-none {size}"] = cases[f"landmark {size}"] + ["--detector", "none"]
    return cases


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--base", required=True, help="src folder of the code before the change.")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--sizes", default="90k")
    parser.add_argument("--results", default=str(RESULTS))
    parser.add_argument("--only", default=None, help="Comma-separated name prefixes of the commands to run.")
    args = parser.parse_args()
    versions = {"base": str(Path(args.base).resolve()), "new": str(SRC)}
    result = {"load_average_start": os.getloadavg(), "cpu_count": os.cpu_count(), "versions": versions,
              "commands": {}}
    with tempfile.TemporaryDirectory(prefix="facereg-pairs-") as tmp:
        for name, argv in commands(args.sizes.split(","), Path(tmp)).items():
            if args.only and not name.startswith(tuple(p.strip() for p in args.only.split(","))):
                continue
            runs: dict = {"base": [], "new": []}
            for version, src in versions.items():    # unmeasured: bytecode and page caches
                run_child(argv, dict(os.environ, PYTHONPATH=src))
            for _ in range(args.repeat):
                for version, src in versions.items():
                    run = run_child(argv, dict(os.environ, PYTHONPATH=src))
                    if run["exit"] != 0:
                        raise SystemExit(f"{name} ({version}): exit {run['exit']}: {run['last_line']}")
                    runs[version].append(run)
            row = {}
            for version, rs in runs.items():
                row[version] = {"wall_s_median": round(statistics.median(r["wall_s"] for r in rs), 3),
                                "cpu_s_median": round(statistics.median(r["cpu_s"] for r in rs), 3),
                                "wall_s": [round(r["wall_s"], 3) for r in rs],
                                "cpu_s": [round(r["cpu_s"], 3) for r in rs],
                                "peak_rss_mb": round(max(r["peak_rss_mb"] for r in rs), 1),
                                "load_1min_before": [r["load_1min"][0] for r in rs]}
            row["new_vs_base_wall"] = round(row["new"]["wall_s_median"] / row["base"]["wall_s_median"], 2)
            row["new_vs_base_cpu"] = round(row["new"]["cpu_s_median"] / max(row["base"]["cpu_s_median"], 1e-3), 2)
            result["commands"][name] = row
            print(f"{name:16s} base {row['base']['wall_s_median']:6.2f} s (cpu {row['base']['cpu_s_median']:5.2f}, "
                  f"{row['base']['peak_rss_mb']:4.0f} MB)  new {row['new']['wall_s_median']:6.2f} s "
                  f"(cpu {row['new']['cpu_s_median']:5.2f}, {row['new']['peak_rss_mb']:4.0f} MB)  "
                  f"x{row['new_vs_base_wall']:.2f} wall, x{row['new_vs_base_cpu']:.2f} cpu  "
                  f"load {min(row['base']['load_1min_before'] + row['new']['load_1min_before']):.1f}-"
                  f"{max(row['base']['load_1min_before'] + row['new']['load_1min_before']):.1f}", flush=True)
    result["load_average_end"] = os.getloadavg()
    results = Path(args.results)
    results.parent.mkdir(exist_ok=True)
    results.write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {results}")


if __name__ == "__main__":
    main()
