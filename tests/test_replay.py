"""vispos process + vispos replay: byte-for-byte reproduction of `vispos run`, bad input."""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest

from vispos.cli import main
from vispos.config import builtin_config_path
from vispos.offline.replay import LogError, read_fix_log

SAMPLE_FRAMES = 10  # frames of the sample quay recording used (speed)


@pytest.fixture(scope="session")
def short_rec(tmp_path_factory):
    """The simulator's `short` scenario written as a recording (frames, attitude, truth, rig)."""
    rec = tmp_path_factory.mktemp("short") / "short"
    assert main(["simulate", "--scenario", "short", str(rec), "--quiet", "--workers", "1"]) == 0
    assert (rec / "attitude.csv").is_file()
    return rec


@pytest.fixture(scope="session")
def quay_subset(sample_quay, tmp_path_factory):
    """The first SAMPLE_FRAMES frames of the sample recording (data/vispos_sample_quay) (images not copied)."""
    rec = tmp_path_factory.mktemp("quay") / "quay"
    rec.mkdir()
    with (sample_quay / "frames.csv").open(newline="") as fh:
        rows = list(csv.DictReader(fh))[:SAMPLE_FRAMES]
    with (rec / "frames.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0].keys()))
        w.writeheader()
        for r in rows:
            r["left"] = str(sample_quay / r["left"])
            r["right"] = str(sample_quay / r["right"])
            w.writerow(r)
    for name in ("rig.json", "truth.csv"):
        shutil.copyfile(sample_quay / name, rec / name)
    return rec


def _run_process_replay(rec, tmp_path, config=None):
    cfg = ["--config", str(config)] if config else []
    assert main(["run", "--recording", str(rec), "--out", str(tmp_path / "run"), "--no-mavlink",
                 "--quiet", *cfg]) == 0
    assert main(["process", "--recording", str(rec), "--out", str(tmp_path / "proc"), "--quiet",
                 "--jobs", "1", *cfg]) == 0
    fixes = tmp_path / "proc" / rec.name / "fixes.jsonl"
    assert main(["replay", str(fixes), "--config", str(config or rec / "rig.json"),
                 "--out", str(tmp_path / "replayed.jsonl"), "--quiet"]) == 0
    return tmp_path / "run", fixes, tmp_path / "replayed.jsonl"


@pytest.fixture(scope="session")
def short_logs(short_rec, tmp_path_factory):
    """(run dir, processed fixes.jsonl, replayed filtered log) of the short scene."""
    return _run_process_replay(short_rec, tmp_path_factory.mktemp("short_logs"))


def test_short_scene_replays_byte_for_byte(short_rec, short_logs):
    run, fixes, replayed = short_logs
    # process writes exactly the run's raw fixes log (same code path, filter off)
    assert fixes.read_bytes() == (run / "fixes.jsonl").read_bytes()
    lines = [json.loads(x) for x in fixes.read_text().splitlines()]
    assert any("attitude" in d for d in lines) and any("frame" in d for d in lines)
    # frames without fixes step the filter too: they are in the log
    n_frames = sum(1 for _ in (short_rec / "frames.csv").open()) - 1
    assert sum("frame" in d for d in lines) == n_frames
    filtered = (run / "filtered.jsonl").read_bytes()
    assert len(filtered) > 1000
    assert replayed.read_bytes() == filtered
    assert (fixes.parent / "truth.csv").is_file()


def test_sample_quay_replays_byte_for_byte(quay_subset, tmp_path):
    run, fixes, replayed = _run_process_replay(quay_subset, tmp_path)
    assert fixes.read_bytes() == (run / "fixes.jsonl").read_bytes()
    filtered = (run / "filtered.jsonl").read_bytes()
    assert filtered.count(b'"status":"ok"') >= 3
    assert replayed.read_bytes() == filtered


def test_replay_with_other_settings_differs(short_rec, short_logs, tmp_path):
    """Replay really runs the filter: other noise settings change the output."""
    run, fixes, _ = short_logs
    import yaml

    from vispos.config import load_config

    cfg = load_config(short_rec / "rig.json").model_dump(mode="json")
    cfg["filter"]["fix_noise_scale"] = 3.0
    p = tmp_path / "other.yaml"
    p.write_text(yaml.safe_dump(cfg))
    assert main(["replay", str(fixes), "--config", str(p), "--out", str(tmp_path / "o.jsonl"),
                 "--quiet"]) == 0
    assert (tmp_path / "o.jsonl").read_bytes() != (run / "filtered.jsonl").read_bytes()


def test_process_many_recordings_in_parallel(short_rec, quay_subset, tmp_path, capsys):
    out = tmp_path / "many"
    assert main(["process", "--recording", str(short_rec), str(quay_subset), "--out", str(out),
                 "--jobs", "2", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "2 of 2 recordings processed" in printed
    assert "short" in printed and "quay" in printed
    for name in ("short", "quay"):
        log = read_fix_log(out / name / "fixes.jsonl")
        assert log.fixes and log.frames
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporaries left


def test_process_reports_a_broken_recording_and_goes_on(short_rec, tmp_path, capsys):
    bad = tmp_path / "empty_rec"
    bad.mkdir()
    assert main(["process", "--recording", str(short_rec), str(bad), "--out",
                 str(tmp_path / "o"), "--jobs", "1", "--quiet"]) == 2
    cap = capsys.readouterr()
    assert "1 of 2 recordings processed" in cap.out
    assert "no frames.csv" in cap.err
    assert (tmp_path / "o" / "short" / "fixes.jsonl").is_file()
    assert not (tmp_path / "o" / "empty_rec").exists()


def _good_lines(short_logs):
    return short_logs[1].read_text().splitlines(keepends=True)


@pytest.mark.parametrize("damage, needle", [
    (lambda ls: ls[:3] + ["this is not json\n"] + ls[3:], "not JSON"),
    (lambda ls: ls[:3] + ['{"t_s": 1.0, "method": "stereo"}\n'] + ls[3:], "missing key(s) marker_id"),
    (lambda ls: [ls[0]] + [x.replace('"method":"stereo"', '"method":"laser"') for x in ls[1:]],
     "unknown method 'laser' (allowed: stereo, mono_left"),
    (lambda ls: ls[:3] + [json.dumps({**json.loads(ls[3]), "t_s": 1e300}) + "\n"] + ls[4:],
     "must be a time in seconds within"),
])
def test_bad_lines_name_file_and_line_and_can_be_skipped(short_rec, short_logs, tmp_path, capsys,
                                                         damage, needle):
    lines = _good_lines(short_logs)
    bad = tmp_path / "bad.jsonl"
    bad.write_text("".join(damage(lines)))
    out = tmp_path / "f.jsonl"
    assert main(["replay", str(bad), "--config", str(short_rec / "rig.json"), "--out", str(out),
                 "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vispos: error: ") and needle in err and f"{bad}:" in err
    assert not out.exists()  # nothing half-written
    with pytest.raises(LogError):
        read_fix_log(bad)
    skipped = read_fix_log(bad, skip_bad=True)
    assert skipped.bad_lines >= 1
    assert main(["replay", str(bad), "--config", str(short_rec / "rig.json"), "--out", str(out),
                 "--quiet", "--skip-bad-lines"]) == 0
    assert "skipped" in capsys.readouterr().out and out.stat().st_size > 0


def test_a_last_line_cut_off_mid_write_is_left_out_and_said_once(short_rec, short_logs, tmp_path,
                                                                  capsys):
    """A pulled plug or kill -9 leaves the last line of a log half-written (issue 25): replay
    and metrics go on without --skip-bad-lines, lose only that line and say so in one line;
    the result is that of the log without it. A bad line elsewhere still stops them (the
    parametrised test above)."""
    lines = _good_lines(short_logs)
    cut = tmp_path / "cut.jsonl"
    cut.write_text("".join(lines[:-1]) + lines[-1][: len(lines[-1]) // 2])
    whole = tmp_path / "whole.jsonl"
    whole.write_text("".join(lines[:-1]))
    outs = []
    for log in (cut, whole):
        out = tmp_path / f"f_{log.stem}.jsonl"
        assert main(["replay", str(log), "--config", str(short_rec / "rig.json"), "--out", str(out),
                     "--quiet"]) == 0
        outs.append(out.read_text())
        said = [ln for ln in capsys.readouterr().out.splitlines() if "cut off mid-write" in ln]
        assert len(said) == (1 if log is cut else 0) and (not said or f"{cut}:{len(lines)}:" in said[0])
    assert outs[0] == outs[1]
    assert read_fix_log(cut).cut_off is not None and read_fix_log(whole).cut_off is None
    from vispos.offline.evaluation import read_filtered_log

    fl = short_logs[2].read_text()  # the replayed filtered log, cut 20 bytes into its last line
    fcut = tmp_path / "fcut.jsonl"
    fcut.write_text(fl[: fl.rstrip().rfind("\n") + 20])
    assert read_filtered_log(fcut).cut_off is not None
    assert len(read_filtered_log(fcut).estimates) + len(read_filtered_log(fcut).gates) == \
        len(fl.splitlines()) - 1


def test_old_logs_without_frame_lines_still_replay(short_logs, tmp_path):
    lines = [x for x in _good_lines(short_logs) if '"frame":' not in x[:10]]
    old = tmp_path / "old.jsonl"
    old.write_text("".join(lines))
    from vispos.config import load_config
    from vispos.offline.replay import replay

    res = replay(load_config(builtin_config_path("thesis")), read_fix_log(old))
    assert res.warnings and "approximate" in res.warnings[0]
    assert len(res.gates) == len(read_fix_log(old).fixes)


def test_metrics_of_a_run_agree_with_the_table_run_prints(short_rec, short_logs, capsys):
    """`vispos metrics` on a run's logs (read back from disk, through the CLI) gives the
    numbers vispos.offline.metrics.evaluate, the table `vispos run` prints, computes."""
    from vispos.geometry import Rig
    from vispos.io.sources import read_truth
    from vispos.offline.metrics import Truth, evaluate

    run, fixes, _ = short_logs
    assert main(["metrics", str(run / "filtered.jsonl"), "--truth", str(short_rec / "truth.csv"),
                 "--config", str(short_rec / "rig.json"), "--fixes", str(fixes), "--json"]) == 0
    m = json.loads(capsys.readouterr().out)
    from vispos.config import load_config
    from vispos.offline.evaluation import read_filtered_log

    filt = read_filtered_log(run / "filtered.jsonl")
    rep = evaluate(Rig.from_config(load_config(short_rec / "rig.json")),
                   Truth(read_truth(short_rec / "truth.csv")), read_fix_log(fixes).fixes,
                   filt.estimates)
    assert m["scored_outputs"] == rep.filtered_count > 5
    assert m["nees_horizontal"]["mean"] == pytest.approx(rep.mean_nees_filtered, rel=1e-12)
    row = rep.row("filtered", "4-7 m")
    assert m["filtered_by_range"]["4-7 m"]["horizontal_m"]["median"] == pytest.approx(row.median_m)
    raw = {(r["group"], r["bin"]): r for r in m["raw_fixes_by_range"]}
    assert raw[("stereo", "4-7 m")]["count"] == rep.row("stereo", "4-7 m").count > 0
    assert m["availability"]["frames"] == 15


def _damage_multi(field_fn):
    """Every multi fix line changed by ``field_fn`` (dict -> dict)."""
    def damage(lines):
        out = []
        for x in lines:
            d = json.loads(x)
            if d.get("method") == "multi":
                d = field_fn(d)
                x = json.dumps(d) + "\n"
            out.append(x)
        return out
    return damage


@pytest.mark.parametrize("damage, needle", [
    (_damage_multi(lambda d: {k: v for k, v in d.items() if k != "cov_pose"}), "multi fix without cov_pose"),
    (_damage_multi(lambda d: {k: v for k, v in d.items() if k != "rpy_rad"}), "multi fix without rpy_rad"),
    (_damage_multi(lambda d: {**d, "cov_pose": np.eye(3).tolist()}), "cov_pose has shape (3, 3), want (6, 6)"),
    (_damage_multi(lambda d: {**d, "rpy_rad": [0.0, 0.0]}), "rpy_rad has shape (2,), want (3,)"),
    (_damage_multi(lambda d: {**d, "marker_id": []}), "not two or more marker ids"),
])
def test_fixes_of_the_wrong_shape_are_kept_out_with_a_record(short_rec, short_logs, tmp_path, damage, needle):
    """A fix log edited or written elsewhere may hold fixes that parse but lack what the
    filter needs (each of these raised inside the filter): each is kept out with a
    ``check shape: ...`` record and the replay goes on."""
    bad = tmp_path / "bad.jsonl"
    bad.write_text("".join(damage(_good_lines(short_logs))))
    out = tmp_path / "f.jsonl"
    assert main(["replay", str(bad), "--config", str(short_rec / "rig.json"), "--out", str(out),
                 "--quiet"]) == 0
    gates = [json.loads(x)["gate"] for x in out.read_text().splitlines() if x.startswith('{"gate"')]
    multi = [g for g in gates if g["method"] == "multi"]
    assert multi and all(g["reason"].startswith("check shape: ") and needle in g["reason"] for g in multi)
    assert all(not g["accepted"] for g in multi)
    assert any(g["accepted"] for g in gates)  # the other fixes still fused


def _replay_lines(lines, short_rec, tmp_path, capsys) -> tuple[str, str]:
    """Replay these log lines: (what it said on stdout and stderr, the filtered log), after
    checking that it ran and that no later input was refused as too late or out of order."""
    bad = tmp_path / "bad.jsonl"
    bad.write_text("".join(lines))
    out = tmp_path / "f.jsonl"
    assert main(["replay", str(bad), "--config", str(short_rec / "rig.json"), "--out", str(out)]) == 0
    said = capsys.readouterr()
    text = out.read_text()
    assert "too_late" not in text and "out_of_order" not in text
    return said.out + said.err, text


def test_an_attitude_line_stamped_far_after_its_frame_is_skipped(short_rec, short_logs, tmp_path, capsys):
    """vispos writes each autopilot sample before the frame it precedes; one stamped 5 s
    later (a corrupt or edited line), fused, carried the filter past every later frame (all
    too late). The replay skips it with a warning; the stall case (samples up to the frame
    after a gap) is not affected."""
    lines = _good_lines(short_logs)
    k = next(i for i, x in enumerate(lines) if x.startswith('{"attitude"') and i > len(lines) // 3)
    d = json.loads(lines[k])
    d["attitude"]["t_s"] += 5.0
    said, text = _replay_lines(lines[:k] + [json.dumps(d) + "\n"] + lines[k + 1:], short_rec, tmp_path, capsys)
    assert "more than 1 s after the frame it precedes" in said
    ref = short_logs[2].read_text()
    assert text.count('"status":"ok"') == ref.count('"status":"ok"')


def test_a_frame_stamped_far_after_the_next_is_not_fused(short_rec, short_logs, tmp_path, capsys):
    """One frame (its fixes and its frame line) stamped 1000 s late in a log: fused, it ended
    the track (every later frame too late). The replay keeps its fixes out with a record
    each and goes on."""
    lines = _good_lines(short_logs)
    frames = [i for i, x in enumerate(lines) if x.startswith('{"frame"')]
    k0, k1 = frames[4] + 1, frames[5]  # the lines of the sixth frame, its frame line last
    out_lines = list(lines)
    n_fixes = 0
    for i in range(k0, k1 + 1):
        d = json.loads(lines[i])
        if "frame" in d:
            d["frame"]["t_s"] += 1000.0
        elif "attitude" not in d:
            d["t_s"] += 1000.0
            n_fixes += 1
        out_lines[i] = json.dumps(d) + "\n"
    said, text = _replay_lines(out_lines, short_rec, tmp_path, capsys)
    assert "is stamped more than 1 s after the next frame" in said
    assert n_fixes > 0 and text.count("check time: its frame is stamped") == n_fixes
    ref = short_logs[2].read_text()
    assert text.count('"status":"ok"') >= ref.count('"status":"ok"') - 1


def test_kill_9_mid_run_leaves_logs_that_replay(tmp_path):
    """The pulled plug, repeated (issue 25): ``vispos run`` killed with SIGKILL at three
    moments while it writes its logs. Each time both logs read back without
    --skip-bad-lines, losing at most a last line cut off mid-write (and saying so), and the
    fixes log replays."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from vispos.offline.evaluation import read_filtered_log

    exe = [sys.executable, "-m", "vispos.cli", "run", "--scenario", "short", "--no-mavlink",
           "--quiet", "--workers", "1"]
    for k, delay_s in enumerate((0.05, 0.4, 1.1)):
        out = tmp_path / f"run{k}"
        p = subprocess.Popen([*exe, "--out", str(out)], cwd=tmp_path, stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL)
        fixes = out / "fixes.jsonl"
        t0 = time.monotonic()
        # until a fix is written (the attitude samples come first; on a loaded machine the
        # first frame's fixes can be seconds later)
        while not (fixes.is_file() and b'"method"' in fixes.read_bytes()) and time.monotonic() - t0 < 120:
            time.sleep(0.01)
        time.sleep(delay_s)
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
        assert fixes.stat().st_size > 0
        log = read_fix_log(fixes)  # no skip_bad: only a cut-off last line may be left out
        assert log.fixes and (log.cut_off is None or "cut off mid-write" in log.cut_off)
        read_filtered_log(out / "filtered.jsonl")
        res = main(["replay", str(fixes), "--config", str(builtin_config_path("thesis")), "--out",
                    str(out / "replayed.jsonl"), "--quiet"])
        assert res == 0
