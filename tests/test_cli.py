"""The `vispos` command end to end: simulate -> recording -> run reads it back."""

from __future__ import annotations

import subprocess
import sys

import numpy as np

from vispos.config import builtin_config_path


def _vispos(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "vispos.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=300)


def test_simulate_then_run_the_recording(tmp_path):
    rec = tmp_path / "rec"
    r = _vispos("simulate", "--scenario", "short", str(rec), "--quiet")
    assert r.returncode == 0, r.stderr
    for name in ("frames.csv", "truth.csv", "attitude.csv", "rig.json"):
        assert (rec / name).is_file(), name
    n_frames = len((rec / "frames.csv").read_text().splitlines()) - 1
    out = tmp_path / "out"
    r = _vispos("run", "--recording", str(rec), "--out", str(out), "--no-mavlink", "--quiet")
    assert r.returncode == 0, r.stderr
    assert f"vispos run: {n_frames} frames (0 skipped)" in r.stdout
    assert "filtered" in r.stdout and "NEES" in r.stdout  # truth.csv present -> table
    assert (out / "fixes.jsonl").stat().st_size > 0 and (out / "filtered.jsonl").stat().st_size > 0


def test_run_in_memory_equals_run_from_the_written_recording(tmp_path):
    """The simulator as a source and its recording on disk give the same filtered log (with
    the scenario's config: the recording's rig.json carries the rig, not the processing
    settings the seed rig's config tunes, e.g. aruco.corner_end_correlation)."""
    rec = tmp_path / "rec"
    assert _vispos("simulate", "--scenario", "short", str(rec), "--quiet").returncode == 0
    a, b = tmp_path / "a", tmp_path / "b"
    ra = _vispos("run", "--scenario", "short", "--out", str(a), "--no-mavlink", "--quiet")
    rb = _vispos("run", "--recording", str(rec), "--config", str(builtin_config_path("thesis")),
                 "--out", str(b), "--no-mavlink", "--quiet")
    assert ra.returncode == 0 and rb.returncode == 0, (ra.stderr, rb.stderr)
    assert (a / "filtered.jsonl").read_bytes() == (b / "filtered.jsonl").read_bytes()
    assert (a / "fixes.jsonl").read_bytes() == (b / "fixes.jsonl").read_bytes()
    ta = np.loadtxt(a / "truth.csv", delimiter=",", skiprows=1)
    tb = np.loadtxt(rec / "truth.csv", delimiter=",", skiprows=1)
    np.testing.assert_allclose(ta, tb, atol=1e-6)


def test_help_lists_the_commands():
    r = _vispos("--help")
    assert r.returncode == 0 and "run" in r.stdout and "simulate" in r.stdout
    r = _vispos("run", "--help")
    for opt in ("--config", "--recording", "--scenario", "--out", "--mavlink", "--no-mavlink"):
        assert opt in r.stdout


def test_run_prints_what_was_kept_out_of_the_filter(tmp_path):
    """The summary names the fixes the checks and gates kept out, with the counts the
    filtered log's gate records give (the short decoy scene: a wrong-size copy of a mapped
    id and unmapped ids)."""
    import json

    out = tmp_path / "out"
    r = _vispos("run", "--scenario", "fault_decoy_short", "--out", str(out), "--no-mavlink", "--quiet")
    assert r.returncode == 0, r.stderr
    counts: dict[str, int] = {}
    for line in (out / "filtered.jsonl").read_text().splitlines():
        g = json.loads(line).get("gate")
        if g and not g["accepted"] and g["reason"].startswith("check"):
            kind = g["reason"].split(":")[0]
            counts[kind] = counts.get(kind, 0) + 1
    assert counts, "the decoy scene has fixes the checks keep out"
    summary = next(s for s in r.stdout.splitlines() if s.strip().startswith("fixes kept out:"))
    for kind, n in counts.items():
        assert f"{n} x {kind}" in summary


def test_run_set_overrides_a_config_key_and_names_a_bad_one(tmp_path):
    """--set KEY=VALUE changes the loaded config (here markers smaller than 500 px are not
    detected, so no fix is made); an unknown key or a bad value is a clear error, no run."""
    rec = tmp_path / "rec"
    assert _vispos("simulate", "--scenario", "short", str(rec), "--quiet").returncode == 0
    r = _vispos("run", "--recording", str(rec), "--out", str(tmp_path / "o"), "--no-mavlink", "--quiet",
                "--set", "aruco.min_marker_px=500")
    assert r.returncode == 0, r.stderr
    assert " 0 fixes" in r.stdout, r.stdout
    r = _vispos("run", "--recording", str(rec), "--no-mavlink", "--quiet", "--set", "filter.heave_sigma=0.02")
    assert r.returncode != 0
    assert "filter.heave_sigma: unknown key" in r.stderr and "heave_sigma_m" in r.stderr
    r = _vispos("run", "--recording", str(rec), "--no-mavlink", "--quiet", "--set", "filter.heave_sigma_m=-1")
    assert r.returncode != 0 and "filter.heave_sigma_m" in r.stderr
    r = _vispos("run", "--recording", str(rec), "--no-mavlink", "--quiet", "--set", "filter.heave_sigma_m")
    assert r.returncode != 0 and "expected KEY=VALUE" in r.stderr
