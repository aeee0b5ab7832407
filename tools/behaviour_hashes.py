"""Fingerprint what the pipeline writes: sha256 of fixes.jsonl and filtered.jsonl per scene.

    python tools/behaviour_hashes.py [--out hashes.json] [--compare before.json]
                                     [--scenes a,b,...] [--jobs N]

For refactors that must not change behaviour (issue 23): record the hashes before
the change, rerun after it with ``--compare`` and every scene must print ``same``.
Each scene is one ``vispos run ... --no-mavlink --quiet --workers 1`` in its own
process (``--jobs`` at a time, default 2), writing into a temporary directory.
Scenes (default all): ``default`` (the built-in thesis docking, what ``./dev.sh run``
does), ``sample`` (data/vispos_sample_quay with config/sample_quay.yaml), and every
built-in scenario of vispos/simulator/scenarios (the fault scenes long and short, and
``short``). Exit status 1 when ``--compare`` finds a difference or a run fails.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VISPOS = [str(Path(sys.executable).parent / "vispos")]  # the console script of this venv
LOGS = ("fixes.jsonl", "filtered.jsonl")


def scenes() -> dict[str, list[str]]:
    """Scene name -> the ``vispos run`` arguments that produce it."""
    out = {"default": [],
           "sample": ["--recording", str(ROOT / "data" / "vispos_sample_quay"),
                      "--config", str(ROOT / "config" / "sample_quay.yaml")]}
    for p in sorted((ROOT / "vispos" / "simulator" / "scenarios").glob("*.yaml")):
        if p.stem != "thesis":
            out[p.stem] = ["--scenario", p.stem]
    return out


def run_scene(name: str, args: list[str]) -> dict[str, str]:
    """{log name: sha256} of one scene's run, or {"error": last lines of its output}."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [*VISPOS, "run", *args, "--out", tmp, "--no-mavlink", "--quiet", "--workers", "1"]
        r = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True)
        if r.returncode != 0:
            return {"error": (r.stdout + r.stderr).strip().splitlines()[-3:]}
        return {log: hashlib.sha256((Path(tmp) / log).read_bytes()).hexdigest() for log in LOGS}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", help="write the hashes to this JSON file")
    ap.add_argument("--compare", help="hashes JSON of an earlier run: print same / DIFFERENT")
    ap.add_argument("--scenes", help="comma list of scene names (default all)")
    ap.add_argument("--jobs", type=int, default=2)
    a = ap.parse_args(argv)
    todo = scenes()
    if a.scenes:
        names = a.scenes.split(",")
        unknown = [n for n in names if n not in todo]
        if unknown:
            ap.error(f"unknown scene(s) {', '.join(unknown)} (have: {', '.join(todo)})")
        todo = {n: todo[n] for n in names}
    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        results = dict(zip(todo, pool.map(lambda kv: run_scene(*kv), todo.items()), strict=True))
    before = json.loads(Path(a.compare).read_text()) if a.compare else {}
    bad = 0
    for name, res in results.items():
        if "error" in res:
            bad += 1
            print(f"{name:32s} FAILED: {' | '.join(res['error'])}")
            continue
        line = "  ".join(f"{log} {res[log][:12]}" for log in LOGS)
        if a.compare:
            verdict = "same" if before.get(name) == res else (
                "not in --compare" if name not in before else "DIFFERENT")
            bad += verdict != "same"
            line += f"  {verdict}"
        print(f"{name:32s} {line}")
    if a.out:
        Path(a.out).write_text(json.dumps(results, indent=1, sort_keys=True) + "\n")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
