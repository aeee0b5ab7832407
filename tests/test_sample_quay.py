"""The independent renderer's recording (data/vispos_sample_quay): the whole pipeline.

Issue targets: raw fix median <= 5 cm (marker relative to the vessel), filtered
median <= 4 cm (dock frame). Scored by vispos.offline.metrics, whose conventions are
checked here against a direct computation too.
"""

from __future__ import annotations

import numpy as np
import pytest

from vispos.config import builtin_config_path, load_config
from vispos.geometry import ned_from_body_rpy
from vispos.io.logs import read_jsonl
from vispos.io.sources import RecordingSource, read_truth
from vispos.offline.metrics import Truth, evaluate
from vispos.pipeline import Pipeline


@pytest.fixture(scope="module")
def run(sample_quay, tmp_path_factory):
    out = tmp_path_factory.mktemp("sample")
    cfg = load_config(builtin_config_path("sample_quay"))
    src = RecordingSource(sample_quay)
    p = Pipeline(cfg, out)
    result = p.run(src, src.attitude())
    return p, result, Truth(read_truth(sample_quay / "truth.csv")), out


def test_raw_and_filtered_accuracy(run):
    p, result, truth, _ = run
    assert result.frames == 24 and result.bad_frames == 0
    rel_errs = []
    for f in result.fixes:
        if f.method == "multi":
            continue
        pos, rpy = truth.at(f.t_s)
        R = ned_from_body_rpy(*rpy)
        m_true = R.T @ (p.rig.markers[f.marker_id].center_ned_m - pos)
        rel_errs.append(np.linalg.norm((R @ (f.p_marker_body_m - m_true))[:2]))
    assert len(rel_errs) > 150
    assert np.median(rel_errs) <= 0.05
    ok = [e for e in result.estimates if e.status == "ok"]
    assert len(ok) >= 20
    filt = [np.linalg.norm(e.p_ned_m[:2] - truth.at(e.t_s)[0][:2]) for e in ok]
    assert np.median(filt) <= 0.04
    rep = evaluate(p.rig, truth, result.fixes, result.estimates)
    assert rep.filtered_count == len(ok)
    assert rep.filtered_outliers_unexplained == 0
    # 2 dof; the issue's [1, 4] with room below 4: measured 1.43 (2026-12-14). It was 2.61
    # before the smoothed edge noise and the heading-arc term, 5.17 with the corners'
    # correlation but not the smoothing (one output at NEES 82), 1.20 with independent corners.
    assert 1.0 <= rep.mean_nees_filtered <= 3.0, rep.mean_nees_filtered
    # raw per-marker fixes: mean NEES per degree of freedom within [0.5, 2] (measured 0.9-1.2)
    for method in ("stereo", "mono"):
        z = [fix_nees(p.rig, truth, f) for f in result.fixes
             if f.method.startswith(method) and f.extra.get("check_failed") is None]
        assert 0.5 <= np.mean(z) / 3.0 <= 2.0, (method, np.mean(z) / 3.0)


def test_learned_corner_sigma_matches_the_true_corner_error(run):
    """The independent renderer's corners: each camera's sigma learned from its mono fits'
    residuals (aruco.residual_sigma_scale) is within 20 % of the rms error of the detected
    corners against the exact projections of the surveyed markers at the true poses
    (measured: rms error 0.133 / 0.139 px, learned 0.112 / 0.133: 0.84 / 0.96 x; with 5 x w
    the mean z^2 of these corners is 1.29)."""
    p, result, truth, _ = run
    for cam_name in ("left", "right"):
        cam = getattr(p.rig, cam_name)
        e2 = []
        for f in result.fixes:
            if f.method != f"mono_{cam_name}":
                continue
            pos, rpy = truth.at(f.t_s)
            m = p.rig.markers[f.marker_id]
            true = cam.project_body((m.corners_ned_m - pos) @ ned_from_body_rpy(*rpy))
            e = np.asarray(f.extra["corners_px"]) - true
            if np.abs(e).max() < 2.0:  # a phantom copy or a decoy is not the marker's corners
                e2.append(np.mean(e ** 2))
        assert len(e2) > 50
        err = float(np.sqrt(np.mean(e2)))
        learned = p.fixmaker.residual_sigma_px(cam_name)
        assert learned is not None
        assert 0.8 <= learned / err <= 1.25, (cam_name, learned, err)
        said = [e for e in result.events if f"{cam_name} camera's corner sigma learned" in e]
        assert len(said) == 1  # said once, when it starts to count


def fix_nees(rig, truth, f) -> float:
    """3-dof NEES of a per-marker fix's body-frame marker position against the truth."""
    pos, rpy = truth.at(f.t_s)
    R = ned_from_body_rpy(*rpy)
    e = f.p_marker_body_m - R.T @ (rig.markers[f.marker_id].center_ned_m - pos)
    return float(e @ np.linalg.solve(f.cov_body_m2, e))


def test_logs_follow_formats(run):
    _, result, _, out = run
    fixes = [d for d in read_jsonl(out / "fixes.jsonl") if "frame" not in d]
    required = {"t_s", "marker_id", "method", "p_marker_body_m", "cov_body_m2", "p_ned_m",
                "cov_ned_m2", "yaw_rad", "yaw_var_rad2", "range_m", "reproj_px"}
    assert len(fixes) == len(result.fixes)
    for d in fixes:
        assert required <= d.keys()
        assert d["method"] in ("stereo", "mono_left", "mono_right", "multi")
        if d["method"] == "multi":
            assert isinstance(d["marker_id"], list) and len(d["cov_pose"]) == 6
        else:
            assert np.asarray(d["cov_body_m2"]).shape == (3, 3)
    lines = read_jsonl(out / "filtered.jsonl")
    gates = [d["gate"] for d in lines if "gate" in d]
    navs = [d for d in lines if "gate" not in d]
    # nothing dropped silently: one gate record per raw fix
    assert len(gates) == len(fixes)
    for g in gates:
        assert {"t_s", "marker_id", "method", "accepted", "nis", "threshold", "reason"} <= g.keys()
    for n in navs:
        assert {"t_s", "p_ned_m", "v_ned_mps", "yaw_rad", "cov_ned_m2", "yaw_var_rad2",
                "status", "reset_counter"} <= n.keys()
        assert n["status"] in ("init", "ok", "coasting", "lost")
    assert [n["t_s"] for n in navs] == sorted(n["t_s"] for n in navs)


def test_metrics_bins_use_true_range(run):
    p, result, truth, _ = run
    rep = evaluate(p.rig, truth, result.fixes, result.estimates)
    # the approach covers 9 m -> 3 m: all three bins have filtered outputs
    for b in ("< 4 m", "4-7 m", "7-12 m"):
        assert rep.row("filtered", b).count > 0
    assert sum(rep.row("filtered", b).count for b in ("< 4 m", "4-7 m", "7-12 m")) == \
        rep.filtered_count


def test_mono_rig_runs_on_the_left_camera_alone(sample_quay, tmp_path):
    """A config without a right camera reads only the left images and still navigates."""
    import yaml

    from vispos.config import config_from_dict

    d = yaml.safe_load(builtin_config_path("sample_quay").read_text())
    del d["cameras"]["right"], d["stereo"]
    cfg = config_from_dict(d)
    result = Pipeline(cfg, tmp_path).run(RecordingSource(sample_quay))
    assert {f.method for f in result.fixes} == {"mono_left", "multi"}
    truth = Truth(read_truth(sample_quay / "truth.csv"))
    ok = [e for e in result.estimates if e.status == "ok"]
    assert len(ok) >= 20
    errs = [np.linalg.norm(e.p_ned_m[:2] - truth.at(e.t_s)[0][:2]) for e in ok]
    assert np.median(errs) <= 0.05
