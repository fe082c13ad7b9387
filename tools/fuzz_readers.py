"""Mutation fuzzing of every file reader: N mutated files per reader, outcomes counted.

    PYTHONPATH=src python tools/fuzz_readers.py [--count 10000] [--only obj,ply_ascii] [--seed 0]

Each case starts from a valid file (tests/io/reader_fuzzing.py writes them), applies 1-4 random
byte edits and calls the reader a user's file goes through. Outcomes: ``ok`` (parsed), ``error``
(a FaceRegError: the wanted answer for a broken file) and anything else, counted per exception type
and place. The process runs under an address-space limit, so a file that makes a reader allocate
gigabytes shows up as MemoryError; calls slower than --slow seconds are counted too.
Exit status 1 when any reader raised something other than a FaceRegError.
"""

from __future__ import annotations

import argparse
import collections
import random
import resource
import shutil
import sys
import tempfile
import time
import traceback
import warnings
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "io"))

import reader_fuzzing  # noqa: E402


def _place(exc: BaseException) -> str:
    frames = traceback.extract_tb(exc.__traceback__)
    ours = [f for f in frames if "facereg" in f.filename] or frames
    frame = ours[-1]
    return f"{Path(frame.filename).name}:{frame.lineno}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=10_000, help="mutations per reader")
    parser.add_argument("--only", default="", help="comma-separated case names")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--slow", type=float, default=2.0, help="seconds a call may take")
    parser.add_argument("--show", type=int, default=0, help="print the first N tracebacks of other exceptions")
    parser.add_argument("--memory-gb", type=float, default=2.0,
                        help="address space allowed above the start-up footprint")
    args = parser.parse_args()
    from facereg.errors import FaceRegError

    shared = REPO.parent / "shared"
    if not shared.is_dir():
        shared = Path("/work/shared") if Path("/work/shared").is_dir() else None
    work = Path(tempfile.mkdtemp(prefix="facereg-fuzz-"))
    try:
        seeds = reader_fuzzing.make_seeds(work / "seeds", shared=shared)
        names = [n for n in seeds if not args.only or n in args.only.split(",")]
        readers = {name: reader_fuzzing.reader_for(name) for name in names}
        with open("/proc/self/status") as status:
            vm = next(int(line.split()[1]) * 1024 for line in status if line.startswith("VmSize"))
        limit = int(vm + args.memory_gb * 2**30)
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        rng = random.Random(args.seed)
        choose = rng.randint
        total_bad = 0
        print(f"{'reader':<16} {'ok':>6} {'error':>6} {'other':>6} {'slow':>5} {'max s':>6}  other exceptions")
        for name in names:
            seed_path = seeds[name]
            case_dir = work / "run" / name
            shutil.copytree(seed_path.parent, case_dir)
            target = case_dir / seed_path.name
            data = seed_path.read_bytes()
            counts = collections.Counter()
            others = collections.Counter()
            slowest = 0.0
            for _ in range(args.count):
                target.write_bytes(reader_fuzzing.mutate(data, choose))
                start = time.perf_counter()
                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter("error")   # a warning a user would see counts as a defect
                        readers[name](target)
                    counts["ok"] += 1
                except FaceRegError:
                    counts["error"] += 1
                except Exception as exc:  # noqa: BLE001 - counting every kind is the point
                    counts["other"] += 1
                    others[f"{type(exc).__name__} {_place(exc)}"] += 1
                    if args.show > 0:
                        args.show -= 1
                        traceback.print_exc()
                        (work.parent / f"fuzz-{name}-{counts['other']}{target.suffix}").write_bytes(
                            target.read_bytes())
                elapsed = time.perf_counter() - start
                slowest = max(slowest, elapsed)
                counts["slow"] += elapsed > args.slow
            total_bad += counts["other"]
            detail = ", ".join(f"{k} x{v}" for k, v in others.most_common(6))
            print(f"{name:<16} {counts['ok']:6d} {counts['error']:6d} {counts['other']:6d} "
                  f"{counts['slow']:5d} {slowest:6.2f}  {detail}", flush=True)
        return 1 if total_bad else 0
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
