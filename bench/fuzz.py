"""Fuzz every input we parse for longer than the test suite does (issue 25).

    python bench/fuzz.py [--inputs N] [--seconds T] [--round R] [--seed S] [--only NAME,NAME]

Runs each property of tests/test_fuzz.py (config YAML, rig.json, frames.csv, attitude.csv,
truth.csv, fixes.jsonl, the MAVLink input stream signed and unsigned split at random byte
boundaries, damaged image files, damaged calibration image sets, --board specs), one pytest
process each, with a 2 s deadline per input (a hang), in rounds of ``--round`` fresh random
inputs (default 500; the test suite runs 150 fixed ones, 12 for a calibration set), each round
with its own seed:

* ``--inputs N`` (default 2000 when --seconds is not given): until N inputs have run;
* ``--seconds T``: until T seconds have passed (the last input finishes); with --inputs
  too, whichever comes first.

``--seed S`` (default: a random one, printed) fixes every round's seed, so a run, and the
failures it finds, repeat (bench/fuzz_plugin.py runs the rounds and counts the inputs).
Prints per parser: the inputs actually run (hypothesis's generated and shrunk inputs the
property ran; not the ones it discarded while generating), rounds, seconds, crashes (an
exception that is not our one-line VisposError, or a property's assertion), hangs (an input
over 2 s), unique failures (by exception type and innermost line of this repository), and
the first failure with the seed of its round. A failure does not stop a parser's run: the
next round goes on. A failure found here becomes a regression test in tests/test_fuzz.py
(``test_regression_*``, left out of the table). Coverage is not measured (hypothesis is
property-based here, not coverage-guided).
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH = Path(__file__).resolve().parent
TESTS = ROOT / "tests" / "test_fuzz.py"


def properties(module: Path = TESTS) -> list[str]:
    tree = ast.parse(module.read_text())
    return [n.name for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("test_")
            and not n.name.startswith("test_regression")]  # fixed inputs, not properties


def run_property(module: Path, name: str, env: dict) -> dict:
    """One property in its own pytest process; what bench/fuzz_plugin.py reported."""
    with tempfile.TemporaryDirectory(prefix="vispos_fuzz_") as tmp:
        report = Path(tmp) / "report.jsonl"
        penv = dict(env, VISPOS_FUZZ_REPORT=str(report),
                    PYTHONPATH=os.pathsep.join(filter(None, [str(BENCH), env.get("PYTHONPATH")])))
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                            "-p", "fuzz_plugin", "-W", "ignore", f"{module}::{name}"],
                           cwd=ROOT, env=penv, capture_output=True, text=True)
        lines = report.read_text().splitlines() if report.is_file() else []
    if lines:
        return json.loads(lines[-1])
    # the process died before the plugin could report (a segfault, a collection error)
    out = (r.stdout + r.stderr).strip().splitlines()
    return {"test": name, "inputs": 0, "rounds": 0, "seconds": time.perf_counter() - t0,
            "failures": [{"kind": "crash", "signature": f"exit {r.returncode}",
                          "message": (out[-1] if out else f"exit {r.returncode}")[:200],
                          "seed": None}]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--inputs", type=int, default=None,
                    help="inputs per parser (default 2000 without --seconds)")
    ap.add_argument("--seconds", type=float, default=None, help="seconds per parser")
    ap.add_argument("--round", type=int, default=500, help="inputs per round (one seed each)")
    ap.add_argument("--seed", type=int, default=None, help="base seed (default: random, printed)")
    ap.add_argument("--only", default=None, help="comma-separated substrings of property names")
    ap.add_argument("--module", type=Path, default=TESTS, help=argparse.SUPPRESS)  # for its test
    args = ap.parse_args(argv)
    inputs = args.inputs if args.inputs is not None or args.seconds is not None else 2000
    seed = args.seed if args.seed is not None else random.randrange(2**31)
    names = properties(args.module)
    if args.only:
        names = [n for n in names if any(k in n for k in args.only.split(","))]
    per_round = max(1, min(args.round, inputs) if inputs is not None else args.round)
    env = dict(os.environ, VISPOS_FUZZ_EXAMPLES=str(per_round), VISPOS_FUZZ_RANDOM="1",
               VISPOS_FUZZ_DEADLINE_MS="2000", VISPOS_FUZZ_SEED=str(seed),
               VISPOS_FUZZ_TOTAL="" if inputs is None else str(inputs),
               VISPOS_FUZZ_SECONDS="" if args.seconds is None else repr(args.seconds))
    budget = " or ".join(filter(None, [f"{inputs} inputs" if inputs is not None else "",
                                       f"{args.seconds:g} s" if args.seconds is not None else ""]))
    print(f"fuzz: {len(names)} parsers, each until {budget}, rounds of {per_round} inputs, "
          f"seed {seed} (repeat with --seed {seed})")
    print(f"{'property':62} {'inputs':>8} {'rounds':>6} {'s':>6} {'crashes':>7} {'hangs':>5} "
          f"{'unique':>6}  first failure")
    failed = 0
    for name in names:
        rep = run_property(args.module, name, env)
        fails = rep["failures"]
        crashes = sum(f["kind"] == "crash" for f in fails)
        hangs = sum(f["kind"] == "hang" for f in fails)
        unique = len({f["signature"] for f in fails})
        first = ""
        if fails:
            failed += 1
            f = fails[0]
            first = f"{f['message'][:90]} (seed {f['seed']})"
        print(f"{name.removeprefix('test_')[:62]:62} {rep['inputs']:>8} {rep['rounds']:>6} "
              f"{rep['seconds']:6.1f} {crashes:>7} {hangs:>5} {unique:>6}  {first}", flush=True)
    print(f"{len(names)} parsers, {failed} with a failure")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
