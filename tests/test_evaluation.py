"""vispos metrics: hand-made logs with known errors, WGS84 truth, bad truth files."""

from __future__ import annotations

import json

import numpy as np
import pymap3d
import pytest

from vispos.cli import main
from vispos.config import builtin_config_path, load_config
from vispos.io.logs import estimate_to_dict, frame_to_dict, gate_to_dict
from vispos.offline.evaluation import TruthError, read_truth_track
from vispos.records import GateRecord, NavEstimate

THESIS = builtin_config_path("thesis")
# body origin 5.2 m south of the quay: the left camera is ~5 m from the markers (bin 4-7 m)
P0 = np.array([-5.2, 0.31, 0.0])
# (t_s, horizontal error north (m), vertical error (m), status)
CASES = [(1.0, 0.10, 0.01, "ok"), (2.0, 0.20, -0.03, "ok"), (3.0, 0.60, 0.02, "ok"),
         (4.0, 0.05, 0.0, "coasting")]


def _truth_rows():
    t = np.arange(0.0, 6.01, 0.5)
    return np.column_stack([t, P0[0] + 0.0 * t, P0[1] + 0.01 * t, P0[2] + 0 * t,
                            0 * t, 0 * t, 0 * t])


def _write_truth(path, rows):
    with path.open("w") as fh:
        fh.write("t_s,north_m,east_m,down_m,roll_rad,pitch_rad,yaw_rad\n")
        for r in rows:
            fh.write(",".join(repr(float(v)) for v in r) + "\n")


def _est(t, dn, dd, status, sigma_m=0.1):
    p = np.array([P0[0] + dn, P0[1] + 0.01 * t, P0[2] + dd])
    cov = np.diag([sigma_m ** 2] * 3)
    return NavEstimate(t, p, np.zeros(3), 0.0, 0.0, 0.0, cov, 1e-4, np.eye(6) * 1e-2, status, 0)


@pytest.fixture()
def logs(tmp_path):
    _write_truth(tmp_path / "truth.csv", _truth_rows())
    lines = []
    for t, dn, dd, st in CASES:
        lines.append({"gate": gate_to_dict(GateRecord(t, 1, "stereo", True, 1.5, 21.1, "fused"))
                      ["gate"]})
        lines.append(estimate_to_dict(_est(t, dn, dd, st)))
    lines.append(gate_to_dict(GateRecord(3.0, 2, "stereo", False, 40.0, 21.1, "NIS 40.0 > gate")))
    lines.append(gate_to_dict(GateRecord(3.0, (1, 2), "multi", False, 2.0, 30.0, "redundant: x")))
    (tmp_path / "filtered.jsonl").write_text("".join(json.dumps(d) + "\n" for d in lines))
    # 5 processed frames: one more than outputs (availability 3 ok / 5)
    frames = [frame_to_dict(t, i, 0) for i, t in enumerate([0.5, 1.0, 2.0, 3.0, 4.0])]
    (tmp_path / "fixes.jsonl").write_text("".join(json.dumps(d) + "\n" for d in frames))
    return tmp_path


def _metrics(tmp_path, truth="truth.csv", extra=()):
    return ["metrics", str(tmp_path / "filtered.jsonl"), "--truth", str(tmp_path / truth),
            "--config", str(THESIS), "--fixes", str(tmp_path / "fixes.jsonl"), *extra]


def test_known_errors(logs, capsys):
    assert main(_metrics(logs, extra=["--json"])) == 0
    m = json.loads(capsys.readouterr().out)
    h = m["filtered_all"]["horizontal_m"]
    assert h["count"] == 3  # the coasting output is not scored
    assert h["median"] == pytest.approx(0.20, abs=1e-9)
    assert h["max"] == pytest.approx(0.60, abs=1e-9)
    assert h["p95"] == pytest.approx(0.20 + 0.9 * 0.40, abs=1e-9)  # linear between 0.2 and 0.6
    v = m["filtered_all"]["vertical_m"]
    assert v["median"] == pytest.approx(0.02, abs=1e-9) and v["max"] == pytest.approx(0.03)
    assert m["filtered_by_range"]["4-7 m"]["horizontal_m"]["count"] == 3
    assert m["outliers_0_5m"] == {"count": 1, "outside_own_99_9_ellipse": 1}  # 0.6 m at 0.1 m
    assert m["availability"]["frames"] == 5 and m["availability"]["fraction"] == pytest.approx(0.6)
    # NEES = (err / 0.1 m)^2: 1, 4, 36
    assert m["nees_horizontal"]["mean"] == pytest.approx((1 + 4 + 36) / 3)
    st = m["gates_by_method"]["stereo"]
    assert (st["considered"], st["accepted"], st["rejected"]) == (5, 4, 1)
    assert st["acceptance"] == pytest.approx(0.8) and st["nis_above_gate"] == 1
    assert m["gates_by_method"]["multi"]["redundant"] == 1
    assert m["status_counts"]["coasting"] == 1


def test_table_for_people(logs, capsys):
    assert main(_metrics(logs)) == 0
    out = capsys.readouterr().out
    for needle in ("4-7 m", "outliers > 50 cm: 1", "availability: 3 ok outputs / 5 frames = 60.0 %",
                   "stereo", "80.0", "NEES"):
        assert needle in out


def test_wgs84_truth_is_converted_through_the_datum(logs, capsys):
    cfg = load_config(THESIS)
    rows = _truth_rows()
    lat, lon, alt = pymap3d.ned2geodetic(rows[:, 1], rows[:, 2], rows[:, 3], cfg.datum.lat_deg,
                                         cfg.datum.lon_deg, cfg.datum.alt_m)
    with (logs / "rtk.csv").open("w") as fh:
        fh.write("t_s,lat_deg,lon_deg,alt_m\n")
        for t, a, b, c in zip(rows[:, 0], lat, lon, alt, strict=True):
            fh.write(",".join(repr(float(v)) for v in (t, a, b, c)) + "\n")
    tr = read_truth_track(logs / "rtk.csv", cfg.datum)
    assert tr.frame == "wgs84" and not tr.has_attitude
    np.testing.assert_allclose(tr.rows[:, 1:4], rows[:, 1:4], atol=1e-6)
    assert main(_metrics(logs, truth="rtk.csv", extra=["--json"])) == 0
    m = json.loads(capsys.readouterr().out)
    assert m["filtered_all"]["horizontal_m"]["median"] == pytest.approx(0.20, abs=1e-6)


@pytest.mark.parametrize("swap, needle", [
    (lambda rows: np.vstack([rows[:4], rows[3:4], rows[4:]]), "repeats the time on line 5"),
    (lambda rows: np.vstack([rows[:3], rows[4:5], rows[3:4], rows[5:]]), "is before the time"),
])
def test_bad_truth_times_name_the_line_and_can_be_skipped(logs, capsys, swap, needle):
    _write_truth(logs / "bad.csv", swap(_truth_rows()))
    assert main(_metrics(logs, truth="bad.csv")) == 2
    err = capsys.readouterr().err
    assert needle in err and f"{logs / 'bad.csv'}:6" in err
    with pytest.raises(TruthError):
        read_truth_track(logs / "bad.csv")
    assert read_truth_track(logs / "bad.csv", skip_bad=True).bad_rows == 1
    assert main(_metrics(logs, truth="bad.csv", extra=["--skip-bad-lines"])) == 0
    assert "1 bad rows skipped" in capsys.readouterr().out


def test_bad_filtered_line_names_file_and_line(logs, capsys):
    text = (logs / "filtered.jsonl").read_text().splitlines(keepends=True)
    text[1] = text[1].replace('"status": "ok"', '"status": "great"')
    (logs / "filtered.jsonl").write_text("".join(text))
    assert main(_metrics(logs)) == 2
    err = capsys.readouterr().err
    assert f"{logs / 'filtered.jsonl'}:2: unknown status 'great'" in err
    assert main(_metrics(logs, extra=["--skip-bad-lines"])) == 0
    assert "bad lines skipped: 1 in the filtered log" in capsys.readouterr().out


def test_report_writes_plots_that_show_the_data(logs, capsys):
    import matplotlib.image as mpimg

    from vispos.geometry import Rig
    from vispos.offline.evaluation import read_filtered_log
    from vispos.offline.report import PLOTS, make_report

    out = logs / "report"
    assert main(["report", str(logs / "filtered.jsonl"), "--truth", str(logs / "truth.csv"),
                 "--config", str(THESIS), "--fixes", str(logs / "fixes.jsonl"),
                 "--out", str(out)]) == 0
    assert "report.md" in capsys.readouterr().out
    md = (out / "report.md").read_text()
    for name in PLOTS:
        png = out / f"{name}.png"
        assert f"({name}.png)" in md
        img = mpimg.imread(png)[..., :3]
        assert img.shape[0] > 300 and img.shape[1] > 500
        ink = (img.min(axis=2) < 0.9).mean()  # not blank: more than axes and text
        assert ink > 0.01, name
    assert "outliers > 50 cm: 1" in md
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    # the data drawn is the log's data
    filt = read_filtered_log(logs / "filtered.jsonl")
    drawn = make_report(Rig.from_config(load_config(THESIS)), read_truth_track(logs / "truth.csv"),
                        filt.estimates, filt.gates, logs / "r2")
    tr = drawn["trajectory"]
    np.testing.assert_allclose(tr["ok_north_m"], [P0[0] + dn for _, dn, _, s in CASES if s == "ok"])
    np.testing.assert_allclose(drawn["error_time"]["horizontal_m"], [0.1, 0.2, 0.6], atol=1e-9)
    g = drawn["gates"]
    assert list(g["methods"]) == ["stereo", "multi"]
    assert list(g["accepted"]) == [4, 0] and list(g["rejected"]) == [1, 0]
    assert list(g["redundant"]) == [0, 1]
    np.testing.assert_allclose(drawn["nis"]["stereo_nis_over_gate"][-1], 40.0 / 21.1)
    assert drawn["ellipses"]["count"][0] == 3
    np.testing.assert_allclose(drawn["ellipses"]["max_sigma_m"], 0.1)
    # the trajectory PNG shows the red filtered track: red pixels exist
    img = mpimg.imread(out / "trajectory.png")[..., :3]
    red = (img[..., 0] > 0.8) & (img[..., 1] < 0.3) & (img[..., 2] < 0.3)
    assert red.sum() > 20
