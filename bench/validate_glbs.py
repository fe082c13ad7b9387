"""Khronos glTF validator over every GLB that `make demo` and the bench scripts write.

    PYTHONPATH=src python bench/validate_glbs.py [FOLDER ...]

Default folders: ``out/demo`` (`make demo`) and ``$FACEREG_CACHE/bench`` (bench/mpeg4_play.py writes
its 76 GLBs there: james raw and registered, a registered synthetic scan with holes, an ICT face).
Every ``*.glb`` below them is validated with the pinned npm ``gltf-validator``
(tests/export/browser/validate.cjs; install with tools/install_browser_deps.sh). Prints one line per
file with issues and the totals, writes bench/results/gltf_validator.json, and exits 1 when any file
has an error (the target is 0), 0 with a note when node or the validator is missing.
"""

from __future__ import annotations

import collections
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "tests" / "export" / "browser" / "validate.cjs"
RESULTS = ROOT / "bench" / "results" / "gltf_validator.json"


def node_modules() -> Path:
    cache = Path(os.environ.get("FACEREG_CACHE", Path.home() / ".cache" / "facereg"))
    return Path(os.environ.get("FACEREG_NODE_DIR", cache / "node")) / "node_modules"


def validate(paths: list[Path], *, batch: int = 20) -> list[dict]:
    """One validator report per GLB (errors, warnings, infos, hints, messages)."""
    env = dict(os.environ, NODE_PATH=str(node_modules()))
    reports = []
    for start in range(0, len(paths), batch):
        chunk = [str(p) for p in paths[start:start + batch]]
        run = subprocess.run(["node", str(SCRIPT), *chunk], capture_output=True, text=True, env=env, timeout=600)
        if run.returncode != 0:
            raise RuntimeError(run.stderr.strip())
        reports += [json.loads(line) for line in run.stdout.splitlines() if line.strip()]
    return reports


def main(argv: list[str]) -> int:
    cache = Path(os.environ.get("FACEREG_CACHE", Path.home() / ".cache" / "facereg"))
    folders = [Path(a) for a in argv] or [ROOT / "out" / "demo", cache / "bench"]
    if shutil.which("node") is None or not (node_modules() / "gltf-validator").is_dir():
        print("validate_glbs: skipped, needs node and npm gltf-validator (tools/install_browser_deps.sh)")
        return 0
    paths = sorted({p for folder in folders if folder.is_dir() for p in folder.rglob("*.glb")})
    reports = validate(paths)
    codes: collections.Counter = collections.Counter()
    for report in reports:
        for message in report["messages"]:
            if message["severity"] <= 1:          # 0 error, 1 warning
                codes[("error" if message["severity"] == 0 else "warning", message["code"])] += 1
        if report["errors"] or report["warnings"]:
            print(f"{report['uri']}: {report['errors']} errors, {report['warnings']} warnings "
                  f"({', '.join(sorted({m['code'] for m in report['messages'] if m['severity'] <= 1}))})")
    errors = sum(r["errors"] for r in reports)
    warnings = sum(r["warnings"] for r in reports)
    by_folder = collections.Counter(str(next(f for f in folders if Path(r["uri"]).is_relative_to(f)))
                                    for r in reports)
    print(f"{len(reports)} GLBs in {', '.join(f'{k} ({v})' for k, v in by_folder.items()) or 'no folder'}: "
          f"{errors} errors, {warnings} warnings")
    RESULTS.parent.mkdir(exist_ok=True)
    RESULTS.write_text(json.dumps({
        "files": len(reports), "errors": errors, "warnings": warnings,
        "folders": {k: v for k, v in by_folder.items()},
        "issues": [{"severity": s, "code": c, "count": n} for (s, c), n in sorted(codes.items())],
        "per_file": [{"file": os.path.relpath(r["uri"], ROOT) if Path(r["uri"]).is_relative_to(ROOT) else r["uri"],
                      "errors": r["errors"], "warnings": r["warnings"], "infos": r["infos"]} for r in reports],
    }, indent=1) + "\n")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
