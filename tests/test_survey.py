"""vispos survey: the marker map of a simulated quay with known marker positions
(tests/setup_sim.py: vispos.simulator, four markers), of the independent renderer's
sample recording, surveyed-point alignment, and the check of a hand-measured map."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
import yaml
from setup_sim import QUAY_MARKERS, quay_config_dict, quay_recording

from vispos.cli import main
from vispos.config import load_config


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    return quay_recording(tmp_path_factory)


def _cfg(tmp_path, name="cfg.yaml", edit=None):
    d = quay_config_dict()
    if edit:
        edit(d)
    p = tmp_path / name
    p.write_text(yaml.safe_dump(d, sort_keys=False))
    return p


def _truth():
    return {i: (np.array(c), f) for i, c, f in QUAY_MARKERS}


def _facing_err(a, b):
    return abs((a - b + 180) % 360 - 180)


def test_survey_from_origin_marker(rec, tmp_path, capsys):
    out = tmp_path / "map.yaml"
    full = tmp_path / "full.yaml"
    assert main(["survey", "--config", str(_cfg(tmp_path)), "--recording", str(rec), "--origin", "1",
                 "--out", str(out), "--config-out", str(full), "--quiet"]) == 0
    rep = json.loads(out.with_suffix(".json").read_text())
    truth = _truth()
    assert {m["id"] for m in rep["markers"]} == set(truth)
    for m in rep["markers"]:
        c, f = truth[m["id"]]
        assert np.linalg.norm(np.array(m["center_ned_m"]) - c) < 0.01, m
        assert _facing_err(m["facing_deg"], f) < 1.0
        assert m["views"] >= 6 and m["rms_px"] < 0.5
    cfg = load_config(full)  # the whole config with the surveyed map, valid
    assert [m.id for m in cfg.markers] == [1, 2, 3, 4]
    text = out.read_text()
    assert "origin (pose given)" in text and "1-sigma" in text and "RMS" in text
    assert yaml.safe_load(text)["markers"][2]["id"] == 3
    assert "marker 4:" in capsys.readouterr().out


def test_survey_aligned_on_surveyed_points(rec, tmp_path):
    out = tmp_path / "map.yaml"
    # origin 2 given a wrong pose (30 cm, 5 deg off): the surveyed points put the map right
    # two recordings (here the same one twice: frames of both are fitted together)
    assert main(["survey", "--config", str(_cfg(tmp_path)), "--recording", str(rec), "--recording",
                 str(rec), "--origin", "2",
                 "--origin-pose", "0.3,0.2,-1.4,175", "--surveyed", "1:0,-0.9,-1.0",
                 "--surveyed", "4:0.05,1.5,-1.3", "--out", str(out), "--quiet"]) == 0
    rep = json.loads(out.with_suffix(".json").read_text())
    truth = _truth()
    for m in rep["markers"]:
        assert np.linalg.norm(np.array(m["center_ned_m"]) - truth[m["id"]][0]) < 0.01, m
    assert all(v < 0.01 for v in rep["surveyed_residuals_m"].values())
    n_frames = len((rec / "frames.csv").read_text().splitlines()) - 1
    assert rep["frames_used"] == 2 * n_frames  # every frame of both shows several markers


def test_check_flags_the_wrong_marker(rec, tmp_path, capsys):
    def shift(d):
        d["markers"][2]["center_ned_m"][1] += 0.10  # marker 3 measured 10 cm off to the east

    rc = main(["survey", "--config", str(_cfg(tmp_path, edit=shift)), "--recording", str(rec),
               "--check", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 1
    lines = {int(ln.split("marker ")[1].split(":")[0]): ln for ln in out.splitlines() if " marker " in ln}
    assert lines[3].startswith("PROBLEM") and "10.0 cm off" in lines[3] and "E -10.0" in lines[3]
    assert all(lines[i].startswith("OK") for i in (1, 2, 4))
    assert "1 of 4 markers disagree" in out
    assert main(["survey", "--config", str(_cfg(tmp_path, "good.yaml")), "--recording", str(rec),
                 "--check", "--quiet"]) == 0


def test_independent_sample_recording(sample_quay, tmp_path, capsys):
    """The other renderer's quay (3 markers, exact map in rig.json): the map checks out to 1 cm."""
    rec = tmp_path / "rec"
    (rec / "left").mkdir(parents=True)
    (rec / "right").mkdir()
    with (sample_quay / "frames.csv").open() as f:
        rows = list(csv.DictReader(f))[::3]  # 8 of 24 frames, the whole approach
    for r in rows:
        for side in ("left", "right"):
            shutil.copy(sample_quay / r[side], rec / r[side])
    with (rec / "frames.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    rc = main(["survey", "--config", str(sample_quay / "rig.json"), "--recording", str(rec),
               "--check", "--tolerance-m", "0.01", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert out.count("OK       marker") == 3


@pytest.mark.parametrize("args, words", [
    (["--ids", "7"], "--ids 7 are not in the config's map: give --size-m"),
    (["--ids", "7", "--size-m", "0.2", "--origin", "7", "--origin-pose", "0,0,0,180"],
     "origin marker 7 is never seen together with another marker"),
    (["--origin", "9"], "--origin 9 is not a survey marker"),
    (["--surveyed", "1:0,0"], "--surveyed N,E,D must be 3 comma-separated numbers"),
    (["--surveyed", "8:0,0,0"], "--surveyed markers 8 are not survey markers"),
])
def test_bad_input(rec, tmp_path, capsys, args, words):
    out = tmp_path / "m.yaml"
    assert main(["survey", "--config", str(_cfg(tmp_path)), "--recording", str(rec), "--out", str(out),
                 "--quiet", *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vispos: error: ") and words in err
    assert not out.exists()
