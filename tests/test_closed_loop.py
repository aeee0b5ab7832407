"""The closed-loop harness against a fake autopilot (tests/fake_boat.py) over real UDP.

The fake boat moves on its own clock (0.4 x wall speed: pacing must follow it, not the
wall); what it receives is decoded by node-mavlink (tests/decoders), not pymavlink. Small
renders (marker supersampling 2, background at half resolution), a few seconds of the
boat's time. Missions and the pure parts (progress, results) are tested on their own.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from fake_boat import FakeBoat
from test_mavlink import decode_ok, node_decoder  # noqa: F401 - the fixture

from vispos.bridges.transports import open_transport
from vispos.sitl.geo import dock2geodetic, geodetic2dock, home_argument
from vispos.sitl.harness import ClosedLoop
from vispos.sitl.mission import MissionError, builtin_missions, load_mission, mission_from_dict
from vispos.sitl.progress import MissionProgress
from vispos.sitl.results import cross_track_m, ok_gaps_s

DATUM = (63.4305, 10.3951, 0.0)  # the thesis config's datum

SHORT = {
    "scenario": "thesis", "fps": 5, "start": {"north_m": -5.0},
    "render": {"marker_supersample": 2, "background_scale": 0.5},
    "legs": [
        {"name": "approach", "phase": "approach", "north_m": -4.3, "east_m": 0.0,
         "speed_mps": 0.5, "arrive_radius_m": 0.1},
        {"name": "berth", "phase": "hold", "north_m": -4.3, "east_m": 0.0, "hold_s": 2.5,
         "arrive_radius_m": 0.1},
        {"name": "leave", "phase": "leave", "north_m": -4.8, "east_m": 0.0, "reverse": True,
         "timeout_s": 1.0}],
    "tail_s": 0.4,
}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One closed-loop run of SHORT against the fake boat at 0.4 x wall speed."""
    out = tmp_path_factory.mktemp("closed_loop")
    boat = FakeBoat(DATUM, -5.0, 0.0, speedup=0.4).start()
    try:
        loop = ClosedLoop(mission_from_dict(SHORT), open_transport(f"udp:127.0.0.1:{boat.port}"),
                          out, max_s=25.0)
        summary = loop.run()
    finally:
        boat.stop()
    return loop, boat, summary, out


def test_frames_are_rendered_from_the_boats_own_poses(run):
    loop, boat, summary, _ = run
    rows = loop.rows
    assert len(rows) >= 30
    for r in rows:
        # SIMSTATE's degE7 quantise the truth to ~1 cm; the stamp is the SYSTEM_TIME before it
        np.testing.assert_allclose([r["truth_n_m"], r["truth_e_m"]], boat.truth_at(r["t_s"]),
                                   atol=0.012)
    n = [r["truth_n_m"] for r in rows]
    assert n[0] < -4.95 and max(n) > -4.45  # the boat did move along its path to the berth


def test_the_estimate_follows_the_path_with_an_honest_covariance(run):
    loop, _, summary, _ = run
    ok = [r for r in loop.rows if r["est_status"] == "ok"]
    assert len(ok) >= 0.8 * len(loop.rows)
    for r in ok:
        err = np.hypot(r["est_n_m"] - r["truth_n_m"], r["est_e_m"] - r["truth_e_m"])
        sigma = np.hypot(r["est_sigma_n_m"], r["est_sigma_e_m"])
        assert err < 0.05 and err < 5 * sigma + 0.005, r
    assert 0.2 < summary["nees_2d_mean"] < 6.0


def test_the_mission_runs_through_its_legs(run):
    loop, boat, summary, _ = run
    # no target while holding: the autopilot keeps station itself (a resent one restarts
    # Rover's waypoint controller, which cannot go astern)
    held = [r["t_s"] for r in loop.rows if r["leg"] == "berth" and r["holding"]]
    assert held[-1] - held[0] > 1.5
    assert not [t for t in boat.targets_at if held[0] + 0.05 < t < held[-1]]
    assert summary["mission_finished"] and summary["legs"]["berth"]["frames"] >= 3
    assert summary["berth_error_m"]["n"] >= 3 and summary["berth_error_m"]["max"] < 0.15
    assert summary["cross_track_m"]["max"] < 0.05  # the fake boat goes straight
    assert boat.armed and boat.mode == 15 and boat.speed == 0.5
    assert np.allclose(boat.target, [-4.8, 0.0])  # the leave leg's target went out
    assert 164 in boat.intervals  # SIMSTATE was asked for


def test_pacing_is_on_the_autopilots_clock(run):
    loop, boat, summary, _ = run
    t = np.array([r["t_s"] for r in loop.rows])
    # the boat's clock starts at 100 s and runs at 0.4 x the wall's speed: frames 0.2 s apart
    # of *its* time (one SIMSTATE period, 0.04 s, of jitter), never 0.2 s of the wall's
    assert t[0] >= 100.0 and t[-1] <= boat.t_s
    dt = np.diff(t)
    # captured on the grid 0.2 s apart (truth interpolated to it); a skipped frame is 0.4 s
    assert np.allclose(dt / 0.2, np.round(dt / 0.2), atol=1e-3) and dt.min() > 0.19
    assert summary["frames_skipped"] == 0 or dt.max() <= 0.45


def test_what_the_autopilot_received_decodes_independently(run, node_decoder, tmp_path):  # noqa: F811
    loop, boat, summary, _ = run
    msgs = decode_ok(node_decoder, b"".join(boat.received), tmp_path)
    vpe = [m["fields"] for m in msgs if m["name"] == "VISION_POSITION_ESTIMATE"]
    sent = [r for r in loop.rows if r["est_sent"]]
    assert len(vpe) == len(sent) == summary["estimates_sent"] > 20
    for v, r in zip(vpe, sent, strict=True):
        assert int(v["usec"]) == round(r["t_s"] * 1e6)  # capture time on the boat's clock
        np.testing.assert_allclose([v["x"], v["y"]], [r["est_n_m"], r["est_e_m"]], atol=1e-5)
    # capture before arrival on the boat's clock; no gap over 0.3 s while ok
    for (usec, _, _, arrived_s) in boat.vision:
        assert usec / 1e6 <= arrived_s
    usec = np.array([int(v["usec"]) for v in vpe]) / 1e6
    assert np.diff(usec).max() <= 0.3 and summary["ok_gap_s"]["over_0.3_s"] == 0
    assert any(m["name"] == "SET_GPS_GLOBAL_ORIGIN" for m in msgs) and summary["origin_confirmed"]
    assert any(m["name"] == "SET_POSITION_TARGET_LOCAL_NED" and m["header"]["sysid"] == 255
               for m in msgs)


def test_the_run_writes_what_a_user_looks_at(run):
    loop, _, summary, out = run
    lines = (out / "closed_loop.jsonl").read_text().splitlines()
    assert len(lines) == len(loop.rows) and json.loads(lines[0])["index"] == 0
    index = [r["index"] for r in loop.rows]  # the camera's counter: one per period since frame 0
    assert all(b > a for a, b in zip(index, index[1:], strict=False))
    assert not [e for e in summary["events"] if "re-stamped" in e]
    # an estimate not sent says why (the bridge's reason), one sent has no reason
    unsent = [r for r in loop.rows if not r["est_sent"] and r["est_status"] is not None]
    assert unsent and all(isinstance(r["est_withheld"], str) and r["est_withheld"] for r in unsent)
    assert all(r["est_withheld"] is None for r in loop.rows if r["est_sent"])
    assert {r["ap_yaw_rad"] for r in loop.rows[5:]} == {0.0}  # the fake boat's ATTITUDE yaw
    csv = (out / "closed_loop.csv").read_text().splitlines()
    assert csv[0].startswith("t_s,index,leg") and len(csv) == len(loop.rows) + 1
    assert json.loads((out / "summary.json").read_text())["frames"] == len(loop.rows)
    assert (out / "filtered.jsonl").stat().st_size > 0


# -- the parts on their own ---------------------------------------------------------


def test_builtin_missions_load_and_name_bad_keys(tmp_path):
    assert {"dock_15m", "dock_25m"} <= set(builtin_missions())
    m = load_mission("dock_15m")
    assert m.start.north_m == -15.0 and m.berth().hold_s == 30.0 and m.legs[-1].reverse
    assert load_mission("dock_25m", {"waves": False}).waves is False
    bad = {**SHORT, "legs": [{**SHORT["legs"][0], "speed_mps": -1}]}
    with pytest.raises(MissionError, match=r"legs\.0\.speed_mps"):
        mission_from_dict(bad)
    with pytest.raises(MissionError, match="fpz: unknown key"):
        mission_from_dict({**SHORT, "fpz": 3})
    with pytest.raises(MissionError, match="no built-in mission named 'nope'"):
        load_mission("nope")


def test_geodetic_round_trip_and_home():
    from vispos.config import DatumConfig

    d = DatumConfig(lat_deg=DATUM[0], lon_deg=DATUM[1], alt_m=0.0)
    for p in ([-15.0, 0.0, 0.0], [-2.0, 3.5, 0.0], [40.0, -25.0, 0.0]):
        np.testing.assert_allclose(geodetic2dock(*dock2geodetic(p, d), d), p, atol=1e-6)
    lat, lon, alt, hdg = (float(x) for x in home_argument(-15.0, 0.0, 0.0, d).split(","))
    assert lat < DATUM[0] and abs((DATUM[0] - lat) * 111_000 - 15.0) < 0.2 and hdg == 0.0
    with pytest.raises(ValueError, match="latitude"):
        geodetic2dock(91.0, 0.0, 0.0, d)


def test_progress_reaches_holds_and_times_out():
    p = MissionProgress(mission_from_dict(SHORT))
    p.start(10.0)
    assert p.leg.name == "approach" and p.update(10.5, -4.6, 0.0) is None
    ch = p.update(11.0, -4.35, 0.02)
    assert ch.leg.name == "berth" and p.leg_from["berth"] == (-4.3, 0.0)
    assert p.update(11.2, -4.3, 0.0) is None and p.holding
    assert p.update(13.6, -4.3, 0.0) is None
    assert p.update(13.7, -4.3, 0.0).leg.name == "leave"
    end = p.update(14.8, -4.4, 0.0)
    assert end.leg is None and "not reached within 1 s" in end.why and p.finished_s == 14.8
    # the approach line starts where the boat is when the mission starts, not where it was put
    q = MissionProgress(mission_from_dict(SHORT))
    assert q.start(1.0, (-5.6, 0.2)).leg.name == "approach" and q.leg_from["approach"] == (-5.6, 0.2)


def test_cross_track_and_gaps_by_hand():
    assert cross_track_m([-10.0, 0.3], [-15.0, 0.0], [-2.0, 0.0]) == pytest.approx(0.3)
    assert cross_track_m([-1.0, 0.0], [-15.0, 0.0], [-2.0, 0.0]) == pytest.approx(1.0)
    rows = [{"t_s": t, "est_status": s, "est_sent": s == "ok" and t != 0.4}
            for t, s in ((0.0, "ok"), (0.2, "ok"), (0.4, "ok"), (0.6, "ok"), (0.8, "coasting"),
                         (1.4, "ok"), (1.6, "ok"))]
    gaps, not_ok = ok_gaps_s(rows)
    assert gaps == pytest.approx([0.2, 0.4, 0.2]) and not_ok == pytest.approx(0.6)


# -- the berth's marker map, refusals, interrupts -----------------------------------

BERTH = [{"id": 1, "size_m": 0.2628, "center_ned_m": [0.0, -0.4, -1.0], "facing_deg": 180.0},
         {"id": 2, "size_m": 0.2628, "center_ned_m": [0.0, 0.4, -1.0], "facing_deg": 180.0},
         {"id": 3, "size_m": 0.8, "center_ned_m": [0.0, -2.5, -1.2], "facing_deg": 180.0}]


def _seen_ids(camera, north_m: float) -> set[int]:
    import cv2

    from vispos.sitl.link import TruthSample

    frame, _ = camera.frame(TruthSample(1.0, np.array([north_m, 0.0, 0.0]), 0.0, 0.0, 0.0,
                                        "simstate"), 0)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    _, ids, _ = det.detectMarkers(frame.left)
    return set() if ids is None else {int(i) for i in ids.ravel()}


def test_the_missions_markers_are_rendered_and_given_to_the_pipeline():
    from vispos.simulator.scenario import load_scenario
    from vispos.sitl.harness import with_mission_markers
    from vispos.sitl.scene import PoseCamera

    m = mission_from_dict({**SHORT, "waves": False, "markers": BERTH})
    rig = load_scenario("thesis").load_rig_config()
    world = with_mission_markers(rig, m)
    assert [k.id for k in world.markers] == [1, 2, 3] and world.markers[2].size_m == 0.8
    assert with_mission_markers(rig, mission_from_dict(SHORT)) is rig  # no map: the rig's
    small = m.render
    assert _seen_ids(PoseCamera(load_scenario("thesis"), False, small, world), -8.0) == {1, 2, 3}
    assert _seen_ids(PoseCamera(load_scenario("thesis"), False, small), -8.0) == {1, 2}
    with pytest.raises(MissionError, match=r"markers\.0\.size_m"):
        mission_from_dict({**SHORT, "markers": [{**BERTH[0], "size_m": -1}]})


def test_builtin_missions_carry_the_berth_and_refuse_settings():
    for name in ("dock_15m", "dock_25m"):
        m = load_mission(name)
        assert {k.id for k in m.markers} == {1, 2, 3, 4}
        assert m.refuse.wait_ok_s == 60.0 and m.refuse.silent_s == 1.0 and m.refuse.hold_mode == 4


def _short_run(tmp_path, mission: dict, north_m: float = -5.0, wall_clock=None):
    boat = FakeBoat(DATUM, north_m, 0.0, speedup=0.4).start()
    try:
        kw = {} if wall_clock is None else {"wall_clock": wall_clock}
        loop = ClosedLoop(mission_from_dict(mission), open_transport(f"udp:127.0.0.1:{boat.port}"),
                          tmp_path, max_s=25.0, **kw)
        summary = loop.run()
    finally:
        boat.stop()
    return loop, boat, summary


def test_no_ok_track_in_time_refuses_without_arming(tmp_path):
    # ok for 2 s is needed before arming: within 1 s it cannot be, so the harness refuses
    loop, boat, summary = _short_run(tmp_path, {**SHORT, "refuse": {"wait_ok_s": 1.0}})
    assert summary["refused"].startswith("our status was not ok for 2 s within 1 s")
    assert not boat.armed and boat.target is None and not summary["mission_finished"]
    assert loop.rows[-1]["t_s"] - loop.rows[0]["t_s"] < 1.6
    assert json.loads((tmp_path / "summary.json").read_text())["refused"] == summary["refused"]


def test_a_track_lost_under_way_puts_the_autopilot_in_hold(tmp_path):
    # a leg that takes the markers out of the view: coasting, then lost; 1 s with no
    # estimate sent -> HOLD
    side = {**SHORT, "legs": [{"name": "sidestep", "phase": "approach", "north_m": -5.0,
                               "east_m": 8.0, "speed_mps": 2.0, "timeout_s": 30.0}]}
    loop, boat, summary = _short_run(tmp_path, side)
    assert "no estimate sent for" in summary["refused"] and "on leg sidestep: HOLD" in summary["refused"]
    assert boat.mode == 4 and apm_hold_commanded(boat)
    last_sent = max(r["t_s"] for r in loop.rows if r["est_sent"])
    # the refusal came 1 s (a skipped frame of slack) after the last estimate sent, not later
    assert 1.0 - 1e-6 <= loop.rows[-1]["t_s"] - last_sent <= 1.0 + 0.21
    assert not loop.rows[-1]["est_sent"] and loop.rows[-2]["t_s"] - last_sent < 1.0
    assert not summary["mission_finished"]


def apm_hold_commanded(boat) -> bool:
    from fake_boat import apm

    return apm.MAV_CMD_DO_SET_MODE in boat.commands


def test_an_interrupt_ends_the_run_with_its_summary(tmp_path):
    import time

    calls = {"n": 0}

    def clock():  # interrupts once the loop has run a while (by call count, not by time)
        calls["n"] += 1
        if calls["n"] == 400:
            raise KeyboardInterrupt
        return time.monotonic()

    loop, boat, summary = _short_run(tmp_path, SHORT, wall_clock=clock)
    assert summary["interrupted"] and any("interrupted" in e for e in summary["events"])
    assert json.loads((tmp_path / "summary.json").read_text())["interrupted"]


def test_the_summary_keeps_each_ekf_test_ratios_worst():
    from vispos.sitl.results import summarise

    rows = [{"t_s": t, "leg": None, "truth_n_m": None, "render_ms": 1.0, "vision_ms": 1.0,
             "ekf_pos_ratio": p, "ekf_vel_ratio": v, "ekf_yaw_ratio": y}
            for t, p, v, y in ((0.0, 0.1, 0.3, None), (0.2, 0.6, 0.2, 0.05), (0.4, None, 0.1, 0.9))]
    s = summarise(rows, {}, ["EKF3 IMU0 is using external nav data", "EKF failsafe"], "simstate")
    assert (s["ekf_pos_ratio_max"], s["ekf_vel_ratio_max"], s["ekf_yaw_ratio_max"]) == (0.6, 0.3, 0.9)
    assert s["failsafe_texts"] == ["EKF failsafe"]


def test_the_berth_error_is_scored_once_the_hold_has_settled():
    """Leg.settle_s: the hold opens at the arrive radius (the first frame that far off by
    construction); the berth error counts from settle_s after it, the entry apart."""
    from vispos.sitl.results import summarise

    # by hand: the hold opens at t = 10.0 s, 0.10 m out, closing to 0.02 m by 11.0 s
    dist = {10.0: 0.10, 10.5: 0.06, 11.0: 0.02, 11.5: 0.03, 12.0: 0.01, 12.5: 0.02}
    rows = [{"t_s": 9.5, "leg": "berth", "phase": "hold", "holding": False, "truth_n_m": -2.2,
             "truth_e_m": 0.0, "target_n_m": -2.0, "target_e_m": 0.0}]
    rows += [{"t_s": t, "leg": "berth", "phase": "hold", "holding": True, "truth_n_m": -2.0 - d,
              "truth_e_m": 0.0, "target_n_m": -2.0, "target_e_m": 0.0} for t, d in dist.items()]
    s = summarise(rows, {}, [], "simstate", {"berth": 1.0})
    assert s["berth_entry_m"]["n"] == 2 and s["berth_entry_m"]["max"] == pytest.approx(0.10)
    assert s["berth_error_m"]["n"] == 4 and s["berth_error_m"]["max"] == pytest.approx(0.03)
    whole = summarise(rows, {}, [], "simstate")  # no settle: every holding frame
    assert whole["berth_error_m"]["n"] == 6 and whole["berth_entry_m"]["n"] == 0
    # only a hold leg settles, and within its hold
    for leg in ({**SHORT["legs"][0], "settle_s": 1.0}, {**SHORT["legs"][1], "settle_s": 2.5}):
        with pytest.raises(MissionError, match="settle_s"):
            mission_from_dict({**SHORT, "legs": [leg, *SHORT["legs"][1:]]})
    assert load_mission("dock_15m").berth().settle_s == load_mission("dock_25m").berth().settle_s == 2.0


def test_the_fix_error_tool_scores_a_fix_against_the_harness_truth(tmp_path, repo_script):
    tool = repo_script("tools/sitl_fix_errors.py")
    # boat 10 m off the wall, 0.5 m east, heading 10 deg; marker 1 at the wall
    yaw = np.radians(10.0)
    true_b = tool.marker_in_body_m([0.0, -0.4, -1.0], [-10.0, 0.5, 0.0], yaw)
    d = np.array([10.0, -0.9])  # the marker from the boat, NED
    assert true_b[0] == pytest.approx(np.cos(yaw) * d[0] + np.sin(yaw) * d[1])
    assert true_b[1] == pytest.approx(-np.sin(yaw) * d[0] + np.cos(yaw) * d[1])
    row = {"t_s": 3.2, "truth_n_m": -10.0, "truth_e_m": 0.5, "truth_d_m": 0.0, "truth_yaw_rad": yaw}
    (tmp_path / "closed_loop.jsonl").write_text(json.dumps(row) + "\n")
    fix = {"t_s": 3.2, "marker_id": 1, "method": "stereo",
           "p_marker_body_m": list(true_b + [0.03, -0.01, 0.0]),
           "cov_body_m2": np.diag([0.01 ** 2, 0.002 ** 2, 1e-4]).tolist()}
    multi = {"t_s": 3.2, "marker_id": [1, 2], "method": "multi", "p_marker_body_m": None}
    (tmp_path / "fixes.jsonl").write_text(json.dumps(multi) + "\n" + json.dumps(fix) + "\n")
    (out,) = tool.fix_errors(tmp_path, {1: [0.0, -0.4, -1.0]})
    assert out["err_x_m"] == pytest.approx(0.03) and out["err_y_m"] == pytest.approx(-0.01)
    # the fix's sigma with the truth's degE7 step (uniform: step^2 / 12) rotated into the body
    qn, qe = (1.1132e-2) ** 2 / 12, (1.1132e-2 * np.cos(np.radians(63.43))) ** 2 / 12
    c, s = np.cos(yaw), np.sin(yaw)
    assert out["sigma_x_m"] == pytest.approx(np.sqrt(0.01 ** 2 + c * c * qn + s * s * qe))
    assert out["sigma_y_m"] == pytest.approx(np.sqrt(0.002 ** 2 + s * s * qn + c * c * qe))
    assert out["range_m"] == pytest.approx(np.linalg.norm(true_b))


def test_plots_are_written_for_a_run(run, tmp_path):
    from vispos.sitl.plot import plot_run

    _, _, _, out = run
    paths = plot_run(out, tmp_path)
    assert [p.name for p in paths] == ["track.png", "errors.png"]
    assert all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000 for p in paths)


def test_the_truth_at_a_grid_time_comes_from_the_samples_around_it():
    # under load several SIMSTATEs arrive in one pump: the one before the latest may already
    # be past the frame's grid time; the kept history still brackets it
    from vispos.config import DatumConfig
    from vispos.sitl.link import AutopilotLink, TruthSample
    from vispos.sitl.mission import LinkSettings

    link = AutopilotLink(None, DatumConfig(lat_deg=DATUM[0], lon_deg=DATUM[1]), LinkSettings())
    for t, n in ((10.00, -15.0), (10.04, -14.98), (10.08, -14.96), (10.12, -14.94)):
        link._set_truth(TruthSample(t, np.array([n, 0.1, 0.0]), 0.0, 0.0, 0.2, "simstate"))
    assert link.previous_truth.t_s == pytest.approx(10.08)  # after the grid time 10.02
    at = link.truth_at(10.02)
    assert at.t_s == 10.02 and at.p_ned_m[0] == pytest.approx(-14.99) and at.yaw_rad == 0.2
    assert link.truth_at(10.04).p_ned_m[0] == -14.98
    assert link.truth_at(9.99) is None and link.truth_at(10.13) is None
    link._set_truth(TruthSample(10.12, np.array([0.0, 0.0, 0.0]), 0.0, 0.0, 0.0, "simstate"))
    assert len(link.truth_history) == 4  # a repeated time is not kept twice


def test_the_commands_flags_become_mission_keys_validated_with_it():
    import argparse

    from vispos.cli.sitl import mission_overrides

    args = argparse.Namespace(calm=True, no_attitude=True, fps=7.0)
    over = mission_overrides(args)
    assert over == {"waves": False, "use_autopilot_attitude": False, "fps": 7.0}
    m = load_mission("dock_15m", over)
    assert (m.waves, m.use_autopilot_attitude, m.fps) == (False, False, 7.0)
    assert mission_overrides(argparse.Namespace(calm=False, no_attitude=False, fps=None)) == {}
    with pytest.raises(MissionError, match="fps"):
        load_mission("dock_15m", {"fps": 100.0})


def test_arming_waits_for_the_autopilots_ekf_position():
    from vispos.sitl.harness import not_ready_to_arm
    from vispos.sitl.link import EkfStatus

    assert not_ready_to_arm(None) == "no EKF_STATUS_REPORT yet"
    assert "no horizontal position yet (flags 0x8)" in not_ready_to_arm(EkfStatus(1.0, 8, 0, 0, 0, 0))
    assert not_ready_to_arm(EkfStatus(1.0, 831, 0.1, 0.1, 0.1, 0.1)) is None  # SITL's, using vision


def test_the_autopilot_leaving_guided_ends_the_run(tmp_path):
    # the boat drops out of GUIDED on its own once under way (as Rover does on an EKF
    # failsafe): the harness says so and stops, it does not score a mission nobody flies
    import threading

    boat = FakeBoat(DATUM, -5.0, 0.0, speedup=0.4).start()

    def drop_out():
        while not (boat.armed and boat.targets_at) and not stop.is_set():
            stop.wait(0.01)
        boat.mode = 4

    stop = threading.Event()
    th = threading.Thread(target=drop_out, daemon=True)
    th.start()
    try:
        loop = ClosedLoop(mission_from_dict(SHORT), open_transport(f"udp:127.0.0.1:{boat.port}"),
                          tmp_path, max_s=25.0)
        summary = loop.run()
    finally:
        stop.set()
        boat.stop()
    assert summary["refused"].startswith("the autopilot left GUIDED (mode 4) on leg approach")
    assert not summary["mission_finished"]
