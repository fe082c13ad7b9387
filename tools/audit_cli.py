"""Audit the command line with bad inputs: every command, bad option values and output paths.

Builds a small work folder (a 2-person synthetic database, its registered dataset, a copy of the
james sample, a .fap file), then runs each case as a subprocess (memory-limited, with a timeout)
and classifies it:

* clean         exit 2 (or 3) with exactly one stderr line starting ``error:``
* traceback     a Python traceback on stderr
* garbage       exit 0 although the input or option is bad
* partial       a failed run left new files (outputs or temporary files) in the work folder
* modified      a file that existed before the run was changed or removed
* other         any other exit (a crash, the memory limit, the timeout)

Usage::

    PYTHONPATH=src python tools/audit_cli.py [--code SRC] [--json OUT.json] [-k SUBSTRING]

``--code`` is the ``src`` folder of the facereg to audit (default: the importable one), so the same
audit runs over an older checkout for a before/after comparison. The work folder is always built
with the facereg this script imports. Needs ../shared (ICT-FaceKit, menpo3d sample, .fap samples).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FACEREG_SHARED", REPO.parent / "shared"))
MEMORY_LIMIT = 3 << 30
RUNNER = "import sys; sys.argv[0] = 'facereg'; from facereg.cli import app; app()"


def build_work(root: Path) -> None:
    """The inputs every case reads (made once, copied fresh before each case that changes them)."""
    env = dict(os.environ, PYTHONPATH=str(REPO / "src"))
    run = [sys.executable, "-c", RUNNER]
    subprocess.run(run + ["data", "synth", "--out", str(root / "db"), "--subjects", "2", "--width", "100",
                          "--height", "120", "--expressions", "neutral,joy", "--workers", "1", "--no-progress"],
                   check=True, env=env)
    subprocess.run(run + ["register-dataset", str(root / "db"), "--out", str(root / "reg"), "--levels", "2",
                          "--workers", "1"], check=True, env=env)
    # A registered dataset whose files are of two runs (other --levels): consumers must refuse it.
    shutil.copytree(root / "reg", root / "reg_mixed")
    for name in ("s00/joy.npy", "s01/neutral.npy"):   # animate s00 reads the first, caricature the second
        subprocess.run([sys.executable, "-c", "import numpy as np, sys; np.save(sys.argv[1], np.zeros((17, 3)))",
                        str(root / "reg_mixed" / name)], check=True, env=env)
    (root / "in").mkdir()
    for name in ("james.obj", "james.obj.mtl", "james.jpg", "james.ljson"):
        shutil.copy(SHARED / "data" / "menpo3d-sample" / name, root / "in" / name)
    shutil.copy(SHARED / "data" / "mpeg4-fap-samples" / "vreng" / "anger.fap", root / "in" / "anger.fap")
    (root / "in" / "empty.obj").write_text("")
    (root / "in" / "cut.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2")
    (root / "in" / "garbage.fap").write_bytes(bytes(range(256)) * 4)
    (root / "user").mkdir()
    (root / "user" / "notes.txt").write_text("the user's own file\n")
    (root / "user" / "face.obj").write_text("# the user's own mesh\n")
    (root / "out").mkdir()


def cases(w: Path) -> list[tuple[str, list[str]]]:
    """(name, argv) of bad inputs; each must exit 2 with one line and write nothing."""
    db, reg, j, lm = str(w / "db"), str(w / "reg"), str(w / "in" / "james.obj"), str(w / "in" / "james.ljson")
    o = str(w / "out")
    face = str(w / "reg" / "s00" / "neutral.obj")
    fap = str(w / "in" / "anger.fap")
    c: list[tuple[str, list[str]]] = []

    def add(name, *argv):
        c.append((name, [str(a) for a in argv]))

    # info / mpeg4 info
    add("info missing", "info", w / "nope.obj")
    add("info folder", "info", w / "in")
    add("info empty", "info", w / "in" / "empty.obj")
    add("info truncated", "info", w / "in" / "cut.obj")
    add("info --unit bogus", "info", j, "--unit", "furlong")
    add("mpeg4 info missing", "mpeg4", "info", w / "nope.fap")
    add("mpeg4 info garbage", "mpeg4", "info", w / "in" / "garbage.fap")
    # render
    for value in ("0", "-5", "60000", "abc"):
        add(f"render --size {value}", "render", j, "-o", f"{o}/r.png", "--size", value)
    for value in ("0", "-1", "1000000000"):
        add(f"render --frames {value}", "render", j, "-o", f"{o}/r.gif", "--frames", value, "--size", "32")
    for value in ("0", "-1", "nan", "inf"):
        add(f"render --fps {value}", "render", j, "-o", f"{o}/r.gif", "--fps", value, "--size", "32")
    for value in ("0", "100"):
        add(f"render --antialias {value}", "render", j, "-o", f"{o}/r.png", "--antialias", value)
    for option in ("--yaw", "--pitch"):
        for value in ("nan", "inf"):
            add(f"render {option} {value}", "render", j, "-o", f"{o}/r.png", option, value, "--size", "32")
    add("render -o .bmp", "render", j, "-o", f"{o}/r.bmp")
    add("render -o folder", "render", j, "-o", o)
    add("render over its texture", "render", j, "-o", w / "in" / "james.jpg")
    add("render over input", "render", j, "-o", j)
    add("render -o user file", "render", j, "-o", w / "user" / "notes.txt")
    # data synth
    synth = ["data", "synth", "--workers", "1", "--no-progress", "--width", "40", "--height", "48"]
    for option, values in {"--subjects": ("-1", "0", "100000"), "--width": ("0", "5", "-3"),
                           "--height": ("-1",), "--noise": ("nan", "-1", "inf"), "--holes": ("nan", "-1"),
                           "--texture-scale": ("0", "100"), "--workers": ("0", "-1"), "--seed": ("-1",)}.items():
        for value in values:
            add(f"synth {option} {value}", *synth, "--out", f"{o}/s", option, value)
    add("synth --expressions bogus", *synth, "--out", f"{o}/s", "--expressions", "boredom")
    add("synth --out a file", *synth, "--out", w / "user" / "notes.txt", "--subjects", "1")
    add("synth --out registered", *synth, "--out", reg, "--subjects", "1")
    add("synth --out user folder", *synth, "--out", w / "user", "--subjects", "1")
    # ict instance
    add("ict --seed -1", "ict", "instance", f"{o}/i.obj", "--seed", "-1")
    add("ict --expression nan", "ict", "instance", f"{o}/i.obj", "--expression", "jawOpen=nan")
    add("ict --expression huge", "ict", "instance", f"{o}/i.obj", "--expression", "jawOpen=1e30")
    add("ict --expression bogus", "ict", "instance", f"{o}/i.obj", "--expression", "bogus=1")
    add("ict --parts bogus", "ict", "instance", f"{o}/i.obj", "--parts", "bogus")
    add("ict -o .xyz", "ict", "instance", f"{o}/i.xyz")
    # fap-visemes
    vis = ["mpeg4", "fap-visemes", "HH AH0 L OW1"]
    for option, values in {"--fps": ("0", "-1", "nan"), "--phoneme-duration": ("0", "-1", "nan"),
                           "--transition": ("-1", "nan")}.items():
        for value in values:
            add(f"fap-visemes {option} {value}", *vis, "-o", f"{o}/v.fap", option, value)
    add("fap-visemes --alphabet bogus", *vis, "-o", f"{o}/v.fap", "--alphabet", "klingon")
    add("fap-visemes -o .txt", *vis, "-o", f"{o}/v.txt")
    # landmark
    land = ["landmark", j, "--model", j, "--model-landmarks", lm]
    add("landmark over model landmarks", *land, "-o", lm)
    for option, value in (("--lam", "nan"), ("--lam", "2"), ("--lam-a", "-1"), ("--lam-s", "inf")):
        add(f"landmark {option} {value}", *land, "-o", f"{o}/l.json", option, value)
    add("landmark --appearance bogus", *land, "-o", f"{o}/l.json", "--appearance", "bogus")
    add("landmark missing model", "landmark", j, "--model", w / "nope.obj", "--model-landmarks", lm, "-o", f"{o}/l.json")
    add("landmark -o .txt", *land, "-o", f"{o}/l.txt")
    # correct (must fail before serving)
    for value in ("-1", "70000"):
        add(f"correct --port {value}", "correct", j, lm, "--port", value, "--no-browser")
    # register
    for value in ("12", "-1", "abc"):
        add(f"register --levels {value}", "register", j, lm, "-o", f"{o}/r.obj", "--levels", value)
    add("register over input", "register", j, lm, "-o", j)
    add("register over its landmarks", "register", j, lm, "-o", w / "in" / "james.ljson")
    add("register -o folder", "register", j, lm, "-o", o)
    add("register -o user mesh", "register", j, lm, "-o", w / "user" / "face.obj", "--levels", "1")
    add("register --base bogus", "register", j, lm, "-o", f"{o}/r.obj", "--base", "bogus")
    add("register -o into registered", "register", j, lm, "-o", f"{reg}/s00/neutral.obj", "--levels", "1")
    # register-dataset
    rd = ["register-dataset", db]
    add("register-dataset --out input", *rd, "--out", db)
    add("register-dataset --out parent", *rd, "--out", w)
    for value in ("12", "-1"):
        add(f"register-dataset --levels {value}", *rd, "--out", f"{o}/rd", "--levels", value)
    for value in ("0", "-1"):
        add(f"register-dataset --workers {value}", *rd, "--out", f"{o}/rd", "--workers", value)
    add("register-dataset --landmarks bogus", *rd, "--out", f"{o}/rd", "--landmarks", "bogus")
    add("register-dataset --base bogus", *rd, "--out", f"{o}/rd", "--base", "bogus", "--levels", "1")
    add("register-dataset missing", "register-dataset", w / "nope", "--out", f"{o}/rd")
    add("register-dataset --out user folder", *rd, "--out", w / "user", "--levels", "1")
    # animate
    an = ["animate", "s00", "--dataset", reg]
    for option, values in {"--hold": ("1e9", "nan", "-1"), "--fps": ("0", "nan", "-3"),
                           "--transition": ("nan", "-1")}.items():
        for value in values:
            add(f"animate {option} {value}", *an, "-o", f"{o}/a.glb", option, value)
    add("animate --ease bogus", *an, "-o", f"{o}/a.glb", "--ease", "bogus")
    add("animate unknown person", "animate", "s99", "--dataset", reg, "-o", f"{o}/a.glb")
    add("animate --sequence bogus", *an, "-o", f"{o}/a.glb", "--sequence", "neutral,boredom")
    add("animate -o .txt", *an, "-o", f"{o}/a.txt")
    add("animate --dataset scans", "animate", "s00", "--dataset", db, "-o", f"{o}/a.glb")
    add("animate -o into registered", *an, "-o", f"{reg}/s00/a.glb")
    add("animate --obj-sequence registered", *an, "-o", f"{o}/a.glb", "--obj-sequence", f"{reg}/s00")
    # transfer / caricature
    tr = ["transfer", "--dataset", reg, "--source-person", "s00", "--target-person", "s01"]
    add("transfer -o registered subject", *tr, "-o", f"{reg}/s00")
    add("transfer --method bogus", *tr, "-o", f"{o}/t.glb", "--method", "bogus")
    add("transfer unknown person", "transfer", "--dataset", reg, "--source-person", "s99", "--target-person", "s01",
        "-o", f"{o}/t.glb")
    add("transfer no inputs", "transfer", "-o", f"{o}/t.glb")
    ca = ["caricature", "--dataset", reg, "--person", "s00"]
    for value in ("nan", "inf", "1e9"):
        add(f"caricature --factor {value}", *ca, "-o", f"{o}/c.obj", "--factor", value)
    add("caricature unknown person", "caricature", "--dataset", reg, "--person", "s99", "-o", f"{o}/c.obj")
    add("caricature -o .txt", *ca, "-o", f"{o}/c.txt")
    add("caricature -o registered", *ca, "-o", f"{reg}/s00/neutral.obj")
    # evaluate
    for value in ("0", "-1"):
        add(f"evaluate transfer --pairs {value}", "evaluate", "transfer", reg, "--pairs", value)
        add(f"evaluate mpeg4 --subjects {value}", "evaluate", "mpeg4", reg, "--subjects", value)
        add(f"evaluate landmarks --subjects {value}", "evaluate", "landmarks", db, "--subjects", value,
            "--out", f"{o}/e", "--no-real-case")
    add("evaluate transfer -o registered", "evaluate", "transfer", reg, "-o", f"{reg}/manifest.json")
    add("evaluate registration -o scans", "evaluate", "registration", db, "--registered", reg, "-o",
        f"{db}/s00/neutral.landmarks.json")
    add("evaluate landmarks --out input", "evaluate", "landmarks", db, "--out", db, "--no-real-case")
    # mpeg4 animation
    ex = ["mpeg4", "expression", "joy", "--face", face]
    for option, values in {"--intensity": ("nan", "-5"), "--duration": ("1e7", "0", "nan", "-1"),
                           "--size": ("0", "60000")}.items():
        for value in values:
            add(f"mpeg4 expression {option} {value}", *ex, "-o", f"{o}/m.glb", option, value)
    add("mpeg4 expression bogus", "mpeg4", "expression", "boredom", "--face", face, "-o", f"{o}/m.glb")
    add("mpeg4 expression over face", *ex, "-o", face)
    mv = ["mpeg4", "visemes", "HH AH0 L OW1", "--face", face]
    for option, values in {"--fps": ("0", "nan"), "--phoneme-duration": ("0", "nan"), "--size": ("0",)}.items():
        for value in values:
            add(f"mpeg4 visemes {option} {value}", *mv, "-o", f"{o}/m.glb", option, value)
    add("mpeg4 play missing", "mpeg4", "play", w / "nope.fap", "--face", face, "-o", f"{o}/m.glb")
    add("mpeg4 play --size 0", "mpeg4", "play", fap, "--face", face, "-o", f"{o}/m.glb", "--size", "0")
    add("mpeg4 play garbage", "mpeg4", "play", w / "in" / "garbage.fap", "--face", face, "-o", f"{o}/m.glb")
    add("mpeg4 fit over neutral", "mpeg4", "fit", f"{reg}/s00/joy.obj", "--neutral", face, "-o", face)
    add("mpeg4 fit -o .txt", "mpeg4", "fit", f"{reg}/s00/joy.obj", "--neutral", face, "-o", f"{o}/f.txt")
    # files of a scan database
    add("x render over a scan's texture", "render", f"{db}/s00/neutral.obj", "-o", f"{db}/s00/neutral.png",
        "--size", "32")
    add("x register a scan over itself", "register", f"{db}/s00/neutral.obj", f"{db}/s00/neutral.landmarks.json",
        "-o", f"{db}/s00/neutral.obj", "--levels", "1")
    add("x animate mixed registrations", "animate", "s00", "--dataset", w / "reg_mixed", "-o", f"{o}/a.glb")
    add("x caricature mixed registrations", "caricature", "--dataset", w / "reg_mixed", "--person", "s00",
        "-o", f"{o}/c.obj")
    return c


def snapshot(root: Path) -> dict[str, str]:
    files = {}
    for path in sorted(root.rglob("*")):
        if path.is_file():
            files[str(path.relative_to(root))] = hashlib.sha1(path.read_bytes()).hexdigest()
        elif path.is_dir():
            files[str(path.relative_to(root)) + "/"] = "dir"
    return files


def _limit_memory():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def classify(code: int | None, stderr: str, before: dict, after: dict) -> str:
    changed = [k for k, v in before.items() if after.get(k) != v]
    added = [k for k in after if k not in before]
    if "Traceback (most recent call last)" in stderr:
        return "traceback"
    if changed:
        return "modified"
    if code == 0:
        return "garbage"
    if added:
        return "partial"
    lines = [line for line in stderr.splitlines() if line.strip()]
    if code in (2, 3) and len(lines) == 1 and lines[0].startswith("error:"):
        return "clean"
    return "other"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--code", type=Path, default=None, help="src folder of the facereg to audit")
    parser.add_argument("--json", type=Path, default=None, help="write the per-case results here")
    parser.add_argument("-k", default="", help="only cases whose name contains this")
    parser.add_argument("--timeout", type=float, default=90.0)
    args = parser.parse_args()
    code_dir = (args.code or REPO / "src").resolve()
    env = dict(os.environ, PYTHONPATH=str(code_dir), PYTHONWARNINGS="ignore")
    results = []
    with tempfile.TemporaryDirectory(prefix="facereg-audit-") as tmp:
        pristine, work = Path(tmp) / "pristine", Path(tmp) / "w"
        pristine.mkdir()
        build_work(pristine)
        # Cases name paths under `work`; it is a fresh copy of `pristine` whenever a case changed it.
        shutil.copytree(pristine, work, symlinks=True)
        clean_state = snapshot(work)
        for name, argv in cases(work):
            if args.k not in name:
                continue
            started = time.perf_counter()
            try:
                proc = subprocess.run([sys.executable, "-c", RUNNER, *argv], env=env, capture_output=True,
                                      text=True, timeout=args.timeout, preexec_fn=_limit_memory,
                                      start_new_session=True)
                code, stderr = proc.returncode, proc.stderr
            except subprocess.TimeoutExpired as exc:
                code, stderr = None, (exc.stderr or b"").decode(errors="replace") if isinstance(exc.stderr, bytes) else (exc.stderr or "")
            after = snapshot(work)
            verdict = classify(code, stderr, clean_state, after)
            results.append({"case": name, "argv": argv, "exit": code, "verdict": verdict,
                            "stderr": stderr.strip().splitlines()[-1:] if stderr.strip() else [],
                            "seconds": round(time.perf_counter() - started, 2)})
            print(f"{verdict:9s} {code!s:>4} {name}: {results[-1]['stderr'][0][:150] if results[-1]['stderr'] else ''}",
                  flush=True)
            if after != clean_state:
                shutil.rmtree(work)
                shutil.copytree(pristine, work, symlinks=True)
    counts = {key: sum(r["verdict"] == key for r in results)
              for key in ("clean", "traceback", "garbage", "partial", "modified", "other")}
    print(f"\n{len(results)} cases against {code_dir}: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"code": str(code_dir), "cases": len(results), "counts": counts,
                                         "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
