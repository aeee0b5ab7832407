"""bench/fuzz.py itself (issue 25): it runs each property for N inputs or T seconds in
rounds of fresh seeded inputs, prints the inputs it actually ran, and finds, counts and
repeats failures by seed. The time budget is checked by its edges (0 s runs nothing; a
long budget with an input cap stops at the cap), never by how long a run took."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench" / "fuzz.py"


def _bench(*args: str) -> tuple[int, dict[str, list[str]], str]:
    """(exit status, table rows by property: [inputs, rounds, s, crashes, hangs, unique,
    first failure...], whole output)."""
    r = subprocess.run([sys.executable, str(BENCH), *args], cwd=ROOT, capture_output=True,
                       text=True, timeout=300)
    out = r.stdout + r.stderr
    lines = out.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("property"))
    rows = {ln.split()[0]: ln.split()[1:] for ln in lines[head + 1:] if ln and " parsers, " not in ln}
    return r.returncode, rows, out


def test_fuzz_bench_runs_rounds_until_its_input_count_and_prints_the_inputs_run():
    rc, rows, out = _bench("--inputs", "30", "--round", "10", "--only", "garbled_truth",
                           "--seed", "1")
    assert rc == 0, out
    inputs, rounds, _, crashes, hangs, unique = rows["a_garbled_truth_csv_gives_rows_or_our_error"][:6]
    assert (int(inputs), int(rounds), int(crashes), int(hangs), int(unique)) == (30, 3, 0, 0, 0)
    assert "seed 1 (repeat with --seed 1)" in out


def test_fuzz_bench_time_budget_stops_the_rounds():
    # a budget of 0 s: the first round runs out without running any input
    rc, rows, out = _bench("--seconds", "0", "--only", "garbled_truth", "--seed", "1")
    assert rc == 0, out
    assert rows["a_garbled_truth_csv_gives_rows_or_our_error"][:2] == ["0", "1"]
    # a long budget with an input cap: rounds go on (fresh seeds) until the cap
    rc, rows, out = _bench("--seconds", "600", "--inputs", "25", "--round", "10", "--only",
                           "garbled_truth", "--seed", "1")
    assert rc == 0, out
    assert rows["a_garbled_truth_csv_gives_rows_or_our_error"][:2] == ["25", "3"]


PROPS = '''
import os, time
from hypothesis import given, settings, strategies as st

N = int(os.environ.get("VISPOS_FUZZ_EXAMPLES", "10"))

@settings(database=None, max_examples=N)
@given(st.integers(0, 10**6))
def test_big_numbers_crash(n):
    if n > 5000:
        raise ValueError(f"too big {n}")

@settings(database=None, max_examples=N, deadline=10)
@given(st.integers(0, 100))
def test_slow_ones_hang(n):
    if n > 50:
        time.sleep(0.03)

@settings(database=None, max_examples=N)
@given(st.integers())
def test_fine(n):
    assert isinstance(n, int)
'''


def test_fuzz_bench_counts_crashes_and_hangs_and_a_seed_repeats_them(tmp_path):
    mod = tmp_path / "test_props.py"
    mod.write_text(PROPS)
    args = ("--module", str(mod), "--inputs", "40", "--round", "20", "--seed", "3")
    rc, rows, out = _bench(*args)
    assert rc == 1, out
    crash = rows["big_numbers_crash"]
    assert int(crash[3]) >= 1 and int(crash[4]) == 0 and int(crash[5]) == 1
    assert "ValueError: too big 5001" in " ".join(crash[6:])  # shrunk to the smallest
    hang = rows["slow_ones_hang"]
    assert int(hang[3]) == 0 and int(hang[4]) >= 1 and "DeadlineExceeded" in " ".join(hang[6:])
    assert rows["fine"][3:6] == ["0", "0", "0"] and int(rows["fine"][0]) == 40
    assert "3 parsers, 2 with a failure" in out
    # the same seed: the same rounds, the same first failure and its seed
    rc2, rows2, _ = _bench(*args)
    assert rc2 == 1 and rows2["big_numbers_crash"][6:] == crash[6:]
    assert rows2["big_numbers_crash"][:2] == crash[:2]
