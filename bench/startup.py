"""Start-up of the command line: import cost of `--help`, `info` and `mpeg4 info`.

For each, the CPU time (user + sys, less sensitive than wall time to other processes on a shared
machine) of a fresh interpreter that imports what the command imports before it does any work, beside
the interpreter's own start-up (``python -c pass``, the floor) measured in the same run; the median of
``--repeat`` runs. ``--code`` compares another checkout's ``src`` folder (e.g. the main branch); the
checkouts' runs alternate case by case.
Children run with the bytecode cache on (a ``PYTHONDONTWRITEBYTECODE`` environment would recompile
every facereg module at each start, which no installed package does).

    PYTHONPATH=src python bench/startup.py [--code ../main/src] [--repeat 7]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CASES = {
    "python -c pass (floor)": "pass",
    "facereg --help": "import sys; sys.argv[1:] = ['--help']; from facereg.cli import app\ntry:\n app()\nexcept SystemExit:\n pass",
    "info (imports before reading)": "import facereg.cli, facereg.io, facereg.mesh, facereg.units",
    "mpeg4 info (imports before reading)": "import facereg.cli, facereg.mpeg4.describe",
}


def cpu_seconds(code: str, src: Path) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    env = dict(os.environ, PYTHONPATH=str(src))
    # With the bytecode cache, as an installed package has its .pyc files (see bench/perf.py).
    if env.pop("PYTHONDONTWRITEBYTECODE", None) is not None:
        env.setdefault("PYTHONPYCACHEPREFIX", str(Path(tempfile.gettempdir()) / "facereg-bench-pycache"))
    subprocess.run([sys.executable, "-c", code], env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--code", type=Path, action="append", default=[], help="another src folder to compare")
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    sources = {"this checkout": REPO / "src", **{str(p): p.resolve() for p in args.code}}
    # Alternated (each case: this checkout, the others, this checkout, ...), so that a load that
    # moves during the run weighs on every checkout alike.
    runs = {label: {name: [] for name in CASES} for label in sources}
    for name, code in CASES.items():
        for src in sources.values():
            cpu_seconds(code, src)   # warm the file and bytecode caches
        for _ in range(args.repeat):
            for label, src in sources.items():
                runs[label][name].append(cpu_seconds(code, src))
    results = {label: {name: round(statistics.median(times), 4) for name, times in cases.items()}
               for label, cases in runs.items()}
    floor_label = "python -c pass (floor)"
    print(f"{'CPU s (median)':40s}" + "".join(f"{label[-28:]:>30s}" for label in sources))
    for name in CASES:
        row = "".join(f"{results[label][name]:>22.3f} ({results[label][name] / results[label][floor_label]:4.1f}x)"
                      for label in sources)
        print(f"{name:40s}{row}")
    load = os.getloadavg()[0]
    print(f"load average {load:.1f} on {os.cpu_count()} cores (figures are noisy on a busy machine)")
    out = REPO / "bench" / "results" / "startup.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"cpu_seconds_median": results, "repeat": args.repeat, "load_average": load,
                               "cpu_count": os.cpu_count()}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
