"""pytest plugin of bench/fuzz.py (loaded with ``-p fuzz_plugin``, bench/ on the path).

Runs each hypothesis property of the session in rounds of fresh seeded inputs until its
budget is spent, counts the inputs it actually ran, and appends one JSON line per property
to ``VISPOS_FUZZ_REPORT``:

* ``VISPOS_FUZZ_EXAMPLES``: inputs per round (tests/test_fuzz.py reads it as max_examples);
* ``VISPOS_FUZZ_SECONDS``: time budget per property (optional);
* ``VISPOS_FUZZ_TOTAL``: inputs per property (optional; without either, one round);
* ``VISPOS_FUZZ_SEED``: base seed; round k of a property runs with the k-th number of
  ``Random("<seed>:<test name>")`` (``hypothesis.seed``), so a run is reproduced by its seed.

An input is counted when the test body runs on it (hypothesis's generate and shrink
phases; inputs it discarded while generating are not). Once the budget is spent the round
in progress finishes without running the body (unless it is shrinking a failure), so a
property stops within about one input of its budget. A failure does not end the run: the
next round goes on with a new seed; the failures are reported by kind (``hang``: over the
hypothesis deadline; ``crash``: any other exception) and signature (exception type and the
innermost frame of this repository), and the first one is raised at the end so pytest
reports the test as failed.
"""

from __future__ import annotations

import json
import os
import random
import time
import traceback
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _leaves(exc: BaseException) -> list[BaseException]:
    """The failures in what hypothesis raised (several distinct ones come as a group)."""
    if isinstance(exc, BaseExceptionGroup):
        return [leaf for e in exc.exceptions for leaf in _leaves(e)]
    return [exc]


def _describe(exc: BaseException, seed: int) -> dict:
    from hypothesis.errors import DeadlineExceeded

    kind = "hang" if isinstance(exc, DeadlineExceeded) else "crash"
    where = "?"
    for fs in traceback.extract_tb(exc.__traceback__):
        if (fs.filename.startswith(str(ROOT)) and "/.venv/" not in fs.filename
                and fs.filename != __file__):
            where = f"{Path(fs.filename).relative_to(ROOT)}:{fs.lineno}"
    msg = (str(exc).strip().splitlines() or [""])[0]
    return {"kind": kind, "signature": f"{type(exc).__name__} at {where}",
            "message": f"{type(exc).__name__}: {msg}"[:200], "seed": seed}


@pytest.hookimpl(tryfirst=True)
def pytest_pyfunc_call(pyfuncitem):
    fn = pyfuncitem.obj
    h = getattr(fn, "hypothesis", None)
    if h is None:
        return None
    from hypothesis import seed as use_seed

    env = os.environ
    seconds = float(env["VISPOS_FUZZ_SECONDS"]) if env.get("VISPOS_FUZZ_SECONDS") else None
    total = int(env["VISPOS_FUZZ_TOTAL"]) if env.get("VISPOS_FUZZ_TOTAL") else None
    rng = random.Random(f"{env.get('VISPOS_FUZZ_SEED', '0')}:{pyfuncitem.name}")
    kwargs = {a: pyfuncitem.funcargs[a] for a in pyfuncitem._fixtureinfo.argnames}
    inner = h.inner_test
    state = {"inputs": 0, "failing": False}
    t0 = time.monotonic()

    def spent() -> bool:
        return ((seconds is not None and time.monotonic() - t0 >= seconds)
                or (total is not None and state["inputs"] >= total))

    def counted(*args, **kw):
        if spent() and not state["failing"]:
            return None  # the budget is spent: the round runs out without the body
        state["inputs"] += 1
        try:
            return inner(*args, **kw)
        except BaseException:
            state["failing"] = True  # hypothesis shrinks it now: let it run to the end
            raise

    h.inner_test = counted
    failures: list[dict] = []
    first: BaseException | None = None
    rounds = 0
    try:
        while True:
            s = rng.getrandbits(64)
            before = state["inputs"]
            rounds += 1
            state["failing"] = False
            use_seed(s)(fn)
            try:
                fn(**kwargs)
            except Exception as exc:  # a failure found: note it, go on with the next seed
                first = first or exc
                failures += [_describe(e, s) for e in _leaves(exc)]
            if (seconds is None and total is None) or spent() or state["inputs"] == before:
                break  # one round asked for, the budget spent, or nothing left to try
    finally:
        h.inner_test = inner
    report = env.get("VISPOS_FUZZ_REPORT")
    if report:
        with open(report, "a") as fh:
            fh.write(json.dumps({"test": pyfuncitem.name, "inputs": state["inputs"],
                                 "rounds": rounds, "seconds": time.monotonic() - t0,
                                 "failures": failures}) + "\n")
    if first is not None:
        raise first
    return True
