"""The default job: `vispos run` with no arguments simulates the thesis experiment.

Runs the real CLI once (module fixture) and scores its logs against the
simulator's truth here, independently of vispos.offline.metrics. Issue targets:
filtered median <= 3 / 8 / 25 cm (< 4, 4-7, 7-12 m from the nearest marker),
raw mono below 4 m median <= 6.5 cm (marker relative to the vessel), no
filtered output more than 50 cm off unless inside its own 99.9 % ellipse.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from vispos.config import builtin_config_path, load_config
from vispos.geometry import Rig, ned_from_body_rpy

CHI2_2_999 = 13.8155


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("thesis")
    r = subprocess.run([sys.executable, "-m", "vispos.cli", "run", "--out", str(out), "--quiet"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    truth = np.loadtxt(out / "truth.csv", delimiter=",", skiprows=1)
    lines = [json.loads(x) for x in (out / "filtered.jsonl").read_text().splitlines()]
    fixes = [json.loads(x) for x in (out / "fixes.jsonl").read_text().splitlines()]
    return r.stdout, truth, lines, fixes


def _truth_at(truth, t):
    return np.array([np.interp(t, truth[:, 0], truth[:, k]) for k in range(1, 7)])


def test_default_run_prints_the_table_and_sends_mavlink(default_run):
    stdout, _, _, _ = default_run
    for needle in ("filtered", "< 4 m", "4-7 m", "7-12 m", "NEES", "thesis / target",
                   "VISION_POSITION_ESTIMATE sent", "udp:127.0.0.1:14550"):
        assert needle in stdout


def test_filtered_accuracy_by_range(default_run):
    _, truth, lines, _ = default_run
    rig = Rig.from_config(load_config(builtin_config_path("thesis")))
    bins = {"<4": [], "4-7": [], "7-12": []}
    bad = 0
    n_ok = 0
    nees = []
    for d in lines:
        if "gate" in d or d["status"] != "ok":
            continue
        n_ok += 1
        x = _truth_at(truth, d["t_s"])
        e = (np.array(d["p_ned_m"]) - x[:3])[:2]
        C = np.array(d["cov_ned_m2"])[:2, :2]
        nees.append(e @ np.linalg.solve(C, e))
        if np.linalg.norm(e) > 0.5 and e @ np.linalg.solve(C, e) <= CHI2_2_999:
            pass  # its own covariance allows for it
        elif np.linalg.norm(e) > 0.5:
            bad += 1
        cam = x[:3] + ned_from_body_rpy(*x[3:]) @ rig.left.t_body_cam_m
        rng = min(np.linalg.norm(m.center_ned_m - cam) for m in rig.markers.values())
        key = "<4" if rng < 4 else "4-7" if rng < 7 else "7-12" if rng < 12 else None
        if key:
            bins[key].append(np.linalg.norm(e))
    assert n_ok > 150
    assert bad == 0
    # honest covariance: mean horizontal NEES near its 2 degrees of freedom
    assert 0.5 < np.mean(nees) < 4.0, np.mean(nees)
    for key, limit in (("<4", 0.03), ("4-7", 0.08), ("7-12", 0.25)):
        assert len(bins[key]) > 20, key
        assert np.median(bins[key]) <= limit, (key, np.median(bins[key]))


def test_raw_mono_below_4m(default_run):
    _, truth, _, fixes = default_run
    rig = Rig.from_config(load_config(builtin_config_path("thesis")))
    errs = []
    for d in fixes:
        if d.get("method") not in ("mono_left", "mono_right"):
            continue
        x = _truth_at(truth, d["t_s"])
        R = ned_from_body_rpy(*x[3:])
        m_true = R.T @ (rig.markers[d["marker_id"]].center_ned_m - x[:3])
        cam = rig.left if d["method"] == "mono_left" else rig.right
        if np.linalg.norm(m_true - cam.t_body_cam_m) < 4.0:
            errs.append(np.linalg.norm((R @ (np.array(d["p_marker_body_m"]) - m_true))[:2]))
    assert len(errs) > 50
    assert np.median(errs) <= 0.065


def test_every_fix_has_a_gate_record(default_run):
    _, _, lines, fixes = default_run
    gates = [d["gate"] for d in lines if "gate" in d]
    real = [d for d in fixes if "attitude" not in d and "frame" not in d]
    assert len(gates) == len(real)
    assert any("attitude" in d for d in fixes)  # the filter's other input travels in the log
    key = lambda d: (d["t_s"], str(d["marker_id"]), d["method"])  # noqa: E731
    assert sorted(map(key, gates)) == sorted(map(key, real))
