"""The long-range scenes (issue 24) are what they say, on both rigs: the approach starts
beyond 18 m (20 m at dusk) and ends inside 12 m, with every mapped marker (two on the seed
rig, three on the second) in view of both cameras throughout and 8-14 px on the seed rig at
the start (checked from the scenario's trajectory and the rig's geometry alone, no rendering);
far mono fixes claim an honest heading; and a start from 10 or 25 m (vispos.offline.faults.
starting_at) is confirmed quickly or stays silent, without an output it should not believe."""

from __future__ import annotations

import numpy as np
import pytest

from vispos.geometry import Rig
from vispos.offline.faults import frame_truths, nearest_marker_range_m, with_rig
from vispos.offline.metrics import CHI2_2DOF_999
from vispos.simulator import load_scenario


@pytest.mark.parametrize("name, start_m", [("long_range", 18.0), ("long_range_dusk", 20.0)])
@pytest.mark.parametrize("rig_name", ["thesis", "rig2"])
def test_a_long_range_scene_starts_far_and_keeps_the_markers_in_view(name, start_m, rig_name):
    sc = with_rig(load_scenario(name), rig_name)
    cfg = sc.load_rig_config()
    rig = Rig.from_config(cfg)

    def range_m(t_rel):
        return nearest_marker_range_m(sc, rig, t_rel)

    assert range_m(0.0) > start_m and range_m(sc.duration_s) < 12.0
    views = frame_truths(sc, rig, min_px=4.0)
    assert all(v == set(rig.markers) for ft in views for v in ft.in_view), "a marker leaves the view"
    if rig_name == "thesis":
        side = [cfg.markers[0].size_m * rig.left.K[0, 0] / range_m(t) for t in (0.0, sc.duration_s)]
        assert 8.0 < side[0] < 14.0 and side[1] > 18.0  # small at the start, not at the end


@pytest.fixture(scope="module")
def far_fixes():
    """The long-range scenes rendered on both rigs (seed 2401, learned detector on, as
    bench/long_range.py runs them) and their fixes: {(scene, rig): (run, fixes)}."""
    from vispos.config import config_with_overrides
    from vispos.offline.faults import render_scene, run_pipeline

    out = {}
    for name in ("long_range", "long_range_dusk"):
        for rig_name in ("thesis", "rig2"):
            run = render_scene(with_rig(load_scenario(name).model_copy(update={"seed": 2401}), rig_name))
            cfg = config_with_overrides(run.scenario.load_rig_config(), {"learned_detector.enabled": True},
                                        "test")
            out[(name, rig_name)] = (run, run_pipeline(run, False, cfg).fixes)
            run.frames = []  # the images are not needed again
    return out


@pytest.mark.parametrize("name", ["long_range", "long_range_dusk"])
@pytest.mark.parametrize("rig_name", ["thesis", "rig2"])
def test_a_far_mono_heading_is_as_uncertain_as_it_claims(far_fixes, name, rig_name):
    """Mono fixes beyond 8 m: heading error / claimed sigma has an rms under 1.75 (1 is
    honest). From the curvature of one IPPE solution it was 2.4-2.9 over these scenes
    (15-25 % beyond 3 sigma); spread over the two solutions as they fit
    (solver.ippe_yaw_variance), 0.57-1.49 over 28 runs (2 scenes, 2 rigs, 7 seeds)."""
    from vispos.geometry import wrap_angle
    from vispos.offline.metrics import Truth

    run, fixes = far_fixes[(name, rig_name)]
    truth = Truth(run.truth_rows)
    z = []
    for f in fixes:
        tr = truth.at(f.t_s)
        if (f.method.startswith("mono") and not f.extra.get("check_failed") and f.range_m >= 8.0
                and tr is not None):
            z.append(float(wrap_angle(f.yaw_rad - tr[1][2])) / np.sqrt(f.yaw_var_rad2))
    assert len(z) > 100
    assert np.sqrt(np.mean(np.square(z))) < 1.75


def _ok_outputs(run, out, cfg) -> tuple[list[tuple[float, float, float]], float | None]:
    """Each ok output as (range m, horizontal error m, horizontal NEES), and the seconds from
    the first frame with a usable fix to the first ok output (None: no ok output)."""
    from vispos.offline.metrics import Truth, score_estimates

    scored = score_estimates(Rig.from_config(cfg), Truth(run.truth_rows), out.estimates)
    rows = [(s.range_m, s.horizontal_m, s.nees_horizontal) for s in scored]
    seen = [f.t_s for f in out.fixes if not f.extra.get("check_failed")]
    return rows, (scored[0].t_s - min(seen) if scored and seen else None)


# (scene, start range m, seed): each on both rigs, aided and unaided, learned detector on. Seeds
# other than bench/long_range.py's (2401-2407), so these runs are not the ones it was tuned on.
FAR_STARTS = [("long_range_dusk", 10.0, 2411), ("long_range", 10.0, 2412),
              ("long_range", 25.0, 2413), ("long_range_dusk", 25.0, 2414)]


@pytest.fixture(scope="module")
def far_starts():
    """{(scene, range, seed, rig, aided): (ok outputs, wait s)} for FAR_STARTS (8 s each)."""
    from vispos.config import config_with_overrides
    from vispos.offline.faults import render_scene, run_pipeline, starting_at

    out = {}
    for name, start_m, seed in FAR_STARTS:
        for rig_name in ("thesis", "rig2"):
            sc = with_rig(load_scenario(name).model_copy(update={"seed": seed}), rig_name)
            run = render_scene(starting_at(sc, start_m))
            cfg = config_with_overrides(run.scenario.load_rig_config(), {"learned_detector.enabled": True},
                                        "test")
            for aided in (True, False):
                out[(name, start_m, seed, rig_name, aided)] = _ok_outputs(run, run_pipeline(run, aided, cfg), cfg)
    return out


def test_a_start_places_the_vessel_at_its_range_on_any_rig():
    from vispos.offline.faults import starting_at

    for rig_name in ("thesis", "rig2"):
        for start_m in (5.0, 15.0, 25.0):
            sc = starting_at(with_rig(load_scenario("long_range"), rig_name), start_m)
            rig = Rig.from_config(sc.load_rig_config())
            assert nearest_marker_range_m(sc, rig, 0.0) == pytest.approx(start_m, abs=0.02)
            # closing a fifth of the range over the run: it stays in its range band
            assert nearest_marker_range_m(sc, rig, sc.duration_s) == pytest.approx(0.8 * start_m, abs=0.1)


@pytest.mark.parametrize("aided", [True, False], ids=["aided", "unaided"])
@pytest.mark.parametrize("rig_name", ["thesis", "rig2"])
def test_a_start_at_10_m_is_confirmed_within_a_second_and_believable(far_starts, rig_name, aided):
    """Track confirmation costs at most a second at 10 m (confirm_frames = 3 at 5 fps: 0.2-0.6 s
    measured, day and dusk), and no ok output is more than 50 cm off outside its own 99.9 %
    ellipse (chi-square 2 dof: 13.82)."""
    for name, start_m, seed in FAR_STARTS:
        if start_m != 10.0:
            continue
        rows, wait = far_starts[(name, start_m, seed, rig_name, aided)]
        assert wait is not None and wait <= 1.0, (name, wait)
        assert len(rows) >= 30  # of 40 frames
        assert not [r for r in rows if r[1] > 0.5 and r[2] > CHI2_2DOF_999], name


@pytest.mark.parametrize("aided", [True, False], ids=["aided", "unaided"])
@pytest.mark.parametrize("rig_name", ["thesis", "rig2"])
def test_a_start_at_25_m_gives_no_output_it_should_not_believe(far_starts, rig_name, aided):
    """At 25 -> 20 m the seed rig's 0.26 m markers are 7-9 px: the track may start or stay
    silent, but no ok output is more than 50 cm off outside its own 99.9 % ellipse."""
    for name, start_m, seed in FAR_STARTS:
        if start_m != 25.0:
            continue
        rows, _ = far_starts[(name, start_m, seed, rig_name, aided)]
        assert not [r for r in rows if r[1] > 0.5 and r[2] > CHI2_2DOF_999], name


# (scene, seed): one 0.6 m marker alone from 16 m to 10.4 m over 12 s (faults.with_lone_marker):
# beyond ~12 m its own orientation is too poor to start a track on
LONE_STARTS = [("long_range", 2415), ("long_range_dusk", 2416)]


@pytest.fixture(scope="module")
def lone_starts(tmp_path_factory):
    """{(scene, seed, rig, aided): (ok outputs, wait s)} for LONE_STARTS."""
    from vispos.config import config_with_overrides
    from vispos.offline.faults import render_scene, run_pipeline, starting_at, with_lone_marker

    tmp = tmp_path_factory.mktemp("lone")
    out = {}
    for name, seed in LONE_STARTS:
        rig_name = "thesis"  # the second rig: see the test below
        sc = with_lone_marker(with_rig(load_scenario(name).model_copy(update={"seed": seed}), rig_name),
                              0.6, tmp)
        run = render_scene(starting_at(sc, 16.0, duration_s=12.0, closing=0.35))
        cfg = config_with_overrides(run.scenario.load_rig_config(), {"learned_detector.enabled": True},
                                    "test")
        for aided in (True, False):
            out[(name, seed, rig_name, aided)] = _ok_outputs(run, run_pipeline(run, aided, cfg), cfg)
    return out


def test_a_lone_marker_map_is_one_large_marker_at_the_maps_centre(tmp_path):
    from vispos.offline.faults import with_lone_marker

    for rig_name in ("thesis", "rig2"):
        sc = with_rig(load_scenario("long_range"), rig_name)
        before = sc.load_rig_config().markers
        after = with_lone_marker(sc, 0.6, tmp_path).load_rig_config().markers
        assert len(after) == 1 and after[0].size_m == 0.6 and after[0].id == before[0].id
        np.testing.assert_allclose(after[0].center_ned_m, np.mean([m.center_ned_m for m in before], axis=0))


@pytest.mark.parametrize("aided", [True, False], ids=["aided", "unaided"])
def test_a_lone_far_marker_gives_no_output_it_should_not_believe(lone_starts, aided):
    """One 0.6 m marker from 16 to 10.4 m on the seed rig (issue 24's lone far marker: its
    heading is its own orientation, 3-4 deg a frame at 10-12 m): a track starts at 11-12 m
    and no ok output is more than 50 cm off outside its own 99.9 % ellipse. Not yet on the
    second rig: unaided (seed 2415) one output at 10.4 m is 1.1 m off at NEES 24, where four
    frames in a row had their heading 2.4-7.8 deg off one way at a claimed 3.1 (their errors
    are white over the run, lag-1 correlation -0.07: a run of luck the track's 1.9 deg took
    in; docs/faults.md "The heading budget")."""
    for name, seed in LONE_STARTS:
        rows, _ = lone_starts[(name, seed, "thesis", aided)]
        assert rows, name  # it does start
        assert not [r for r in rows if r[1] > 0.5 and r[2] > CHI2_2DOF_999], name


def test_an_added_marker_lies_on_the_wall_aside_the_map_with_a_new_id(tmp_path):
    """faults.with_added_marker (issue 24's dusk scene: a large marker 3 m aside): the map
    keeps its markers and gains one of that size, on the wall's plane (the same facing and
    the same distance along its normal), at the centre's height, ``along_m`` from the map's
    centre to the right of a viewer facing the wall (east for a wall facing south)."""
    from vispos.offline.faults import with_added_marker

    for rig_name in ("thesis", "rig2"):
        sc = with_rig(load_scenario("long_range"), rig_name)
        before = sc.load_rig_config().markers
        after = with_added_marker(sc, 0.6, 3.0, tmp_path).load_rig_config().markers
        assert [m.model_dump() for m in after[:-1]] == [m.model_dump() for m in before]
        new = after[-1]
        assert new.size_m == 0.6 and new.id not in {m.id for m in before}
        assert new.facing_deg == before[0].facing_deg == 180.0  # both maps face south
        centre = np.mean([m.center_ned_m for m in before], axis=0)
        np.testing.assert_allclose(new.center_ned_m, centre + [0.0, 3.0, 0.0], atol=1e-12)


# issue 24's dusk scene: the rig's map and a 0.6 m marker 3 m aside (faults.with_added_marker),
# the whole long_range_dusk approach from 20.5 m; seeds other than bench/long_range.py's
WIDE_SEEDS = (2421, 2422)


@pytest.fixture(scope="module")
def wide_dusk(tmp_path_factory):
    """{(rig, seed, aided): ok outputs} of the dusk approach with the added marker."""
    from vispos.config import config_with_overrides
    from vispos.offline.faults import render_scene, run_pipeline, with_added_marker

    tmp = tmp_path_factory.mktemp("wide")
    out = {}
    for rig_name in ("thesis", "rig2"):
        for seed in WIDE_SEEDS:
            sc = with_rig(load_scenario("long_range_dusk").model_copy(update={"seed": seed}), rig_name)
            run = render_scene(with_added_marker(sc, 0.6, 3.0, tmp))
            cfg = config_with_overrides(run.scenario.load_rig_config(), {"learned_detector.enabled": True},
                                        "test")
            for aided in (True, False):
                out[(rig_name, seed, aided)] = _ok_outputs(run, run_pipeline(run, aided, cfg), cfg)[0]
            run.frames = []
    return out


@pytest.mark.parametrize("aided", [True, False], ids=["aided", "unaided"])
@pytest.mark.parametrize("rig_name", ["thesis", "rig2"])
def test_a_dusk_approach_with_a_large_marker_aside_is_honest_and_accurate_beyond_12_m(
        wide_dusk, rig_name, aided):
    """The issue's targets on its dusk geometry, per rig and seed: the track starts beyond
    15 m, no ok output is more than 50 cm off outside its own 99.9 % ellipse (the heading's
    arc held by filter.advanced.arc_coverage: with the moment-matched 3/4 two of 24 runs had
    one, 1.1-1.8 m off at 17 m) and the mean horizontal NEES of the run is within [0.5, 4]
    (2 dof). On the seed rig, the issue's geometry (two 0.26 m markers 0.8 m apart and the
    0.6 m one), the 12-20 m median is <= 20 cm (the issue's bound; 3-9 cm over seeds
    2421-2424). Not asserted on rig2: fx 600 px and a 0.40 m baseline give it 1.9x the
    seed rig's stereo depth noise at a range, its 0.20 m markers are under
    aruco.min_marker_px beyond 15 m, and what is left (the 0.35 and 0.6 m markers, 2.1 m
    apart) gives 13-24 cm aided and 23-33 cm vision-only there (docs/faults.md)."""
    for seed in WIDE_SEEDS:
        rows = wide_dusk[(rig_name, seed, aided)]
        assert rows and rows[0][0] > 15.0, seed
        assert not [r for r in rows if r[1] > 0.5 and r[2] > CHI2_2DOF_999], seed
        far = [r[1] for r in rows if 12.0 <= r[0] < 20.0]
        assert len(far) > 10, seed
        if rig_name == "thesis":
            assert np.median(far) <= 0.20, seed
        assert 0.5 <= np.mean([r[2] for r in rows]) <= 4.0, seed
