"""bench/fix_honesty.py scores each raw fix against truth through the filter's measurement
model; on the short scene its stereo fixes' centre NEES per dof is what the fixes' own
body-frame covariance and the true marker centre give, computed here without that model."""

from __future__ import annotations

import numpy as np
import pytest

from vispos.geometry import Rig, ned_from_body_rpy
from vispos.offline.faults import render_scene, run_pipeline
from vispos.offline.metrics import Truth


def test_fix_honesty_scores_a_stereo_fix_by_its_own_covariance(repo_script):
    mod = repo_script("bench/fix_honesty.py")
    run = render_scene("short", workers=1)
    cfg = run.scenario.load_rig_config()
    rows = mod.fix_rows(cfg, run)
    methods = {m for m, *_ in rows}
    assert {"stereo", "multi"} <= methods and any(m.startswith("mono") for m in methods)
    # the same fixes again, scored directly: the marker centre in the body frame, R^T (c - p)
    rig = Rig.from_config(cfg)
    truth = Truth(run.truth_rows)
    direct = []
    for f in run_pipeline(run, aided=False, cfg=cfg).fixes:
        if f.method != "stereo" or (f.extra or {}).get("check_failed") or truth.at(f.t_s) is None:
            continue
        pos, rpy = truth.at(f.t_s)
        d = f.p_marker_body_m - (rig.markers[f.marker_id].center_ned_m - pos) @ ned_from_body_rpy(*rpy)
        direct.append(float(d @ np.linalg.solve(f.cov_body_m2, d)) / 3.0)
    bench = [nees for m, _, nees, _ in rows if m == "stereo"]
    assert len(bench) == len(direct) > 10
    assert np.mean(bench) == pytest.approx(np.mean(direct), rel=1e-6)
