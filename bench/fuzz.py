"""Fuzz every input we parse for longer than the test suite does (issue 25).

    python bench/fuzz.py [--inputs N] [--only NAME,NAME]

Runs each property of tests/test_fuzz.py (config YAML, rig.json, frames.csv, attitude.csv,
truth.csv, fixes.jsonl, the MAVLink input stream signed and unsigned split at random byte
boundaries, damaged image files) for ``--inputs`` fresh random inputs (default 2000; the test
suite runs 150 fixed ones), one pytest process each, with a 2 s deadline per input (a hang).
Prints per parser: inputs, seconds, crashes (an exception that is not our one-line
VisposError), hangs (an input over 2 s), and the first failure hypothesis shrank to. A
failure found here becomes a regression test in tests/test_fuzz.py. Coverage is not
measured (hypothesis is property-based here, not coverage-guided).
"""

from __future__ import annotations

import argparse
import ast
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TESTS = ROOT / "tests" / "test_fuzz.py"


def properties() -> list[str]:
    tree = ast.parse(TESTS.read_text())
    return [n.name for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("test_")
            and not n.name.startswith("test_regression")]  # fixed inputs, not properties


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", type=int, default=2000)
    ap.add_argument("--only", default=None, help="comma-separated substrings of property names")
    args = ap.parse_args(argv)
    names = properties()
    if args.only:
        names = [n for n in names if any(k in n for k in args.only.split(","))]
    env = dict(os.environ, VISPOS_FUZZ_EXAMPLES=str(args.inputs), VISPOS_FUZZ_RANDOM="1",
               VISPOS_FUZZ_DEADLINE_MS="2000")
    print(f"{'property':70} {'inputs':>7} {'s':>6} {'crashes':>7} {'hangs':>5}  first failure")
    failed = 0
    for name in names:
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-x",
                            f"{TESTS}::{name}"], cwd=ROOT, env=env, capture_output=True, text=True)
        dt = time.perf_counter() - t0
        out = r.stdout + r.stderr
        hang = "DeadlineExceeded" in out
        crash = r.returncode != 0 and not hang
        first = ""
        if r.returncode != 0:
            failed += 1
            errs = [ln for ln in out.splitlines() if ln.startswith("E ")]
            first = (errs[0][2:].strip() if errs else out.strip().splitlines()[-1])[:80]
        print(f"{name.removeprefix('test_')[:70]:70} {args.inputs:>7} {dt:6.1f} {int(crash):>7} "
              f"{int(hang):>5}  {first}", flush=True)
    print(f"{len(names)} parsers, {failed} with a failure")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
