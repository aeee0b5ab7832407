"""vispos tune: improves a poor config on held-back data; workers share a PostgreSQL study."""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml
from fixsim import approach_scenario, write_synthetic_log

from vispos.cli import main
from vispos.config import builtin_config_path, load_config
from vispos.offline.tune import Problem, objective_from_metrics, params_to_filter

TRIALS = 10


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A 12 s synthetic approach (60 frames, no rendering) and a deliberately poor config:
    fixes trusted 5x too much, almost no process noise, a tight gate, and the heading budget
    off (its frames' scatter would learn most of the 5x back: filter.steps.heading_budget)."""
    d = tmp_path_factory.mktemp("tune")
    fixes, truth = write_synthetic_log(approach_scenario(d, duration_s=12.0), d)
    cfg = load_config(builtin_config_path("thesis")).model_dump(mode="json")
    cfg["filter"].update(fix_noise_scale=0.2, accel_noise_mps2=0.01, yaw_accel_noise_radps2=0.002,
                         gate_probability=0.8)
    cfg["filter"]["steps"]["heading_budget"] = False
    poor = d / "poor.yaml"
    poor.write_text(yaml.safe_dump(cfg))
    return d, fixes, truth, poor


def _tune(scene, out, *extra):
    _, fixes, truth, poor = scene
    return main(["tune", "--config", str(poor), "--fixes", str(fixes), "--truth", str(truth),
                 "--out", str(out), "--quiet", *extra])


def test_tune_lowers_the_held_back_objective(scene, tmp_path, capsys):
    assert _tune(scene, tmp_path / "a", "--trials", str(TRIALS), "--seed", "2") == 0
    printed = capsys.readouterr().out
    assert "held-back objective" in printed
    best = load_config(tmp_path / "a" / "best.yaml")
    _, fixes, truth, poor = scene
    start_cfg = load_config(poor)
    problem = Problem(start_cfg, str(fixes), str(truth), 0.3)
    before = problem.evaluate({})
    after = Problem(best, str(fixes), str(truth), 0.3).evaluate({})
    # on the part it tuned on and, the point, on the part it never saw
    assert after["tune"]["J"] < before["tune"]["J"]
    gain = before["holdout"]["J"] - after["holdout"]["J"]
    print(f"held-back J {before['holdout']['J']:.4f} -> {after['holdout']['J']:.4f} m "
          f"(-{100 * gain / before['holdout']['J']:.0f} %)")
    # seed 2, 10 trials: 0.143 -> 0.028 m (-80 %) when written; ask for at least -40 %
    assert after["holdout"]["J"] < 0.6 * before["holdout"]["J"], (before, after)
    assert after["holdout"]["median_h_m"] < before["holdout"]["median_h_m"]
    # the written config is the whole starting config with only the filter settings changed
    b, s0 = best.model_dump(mode="json"), start_cfg.model_dump(mode="json")
    assert b.pop("filter") != s0.pop("filter")
    assert b == s0
    # the report and the trial table
    rep = (tmp_path / "a" / "tune_report.md").read_text()
    assert "Best 10 trials" in rep
    rows = (tmp_path / "a" / "trials.csv").read_text().splitlines()
    assert len(rows) == TRIALS + 1


def test_same_seed_same_trials(scene, tmp_path):
    for name in ("x", "y"):
        assert _tune(scene, tmp_path / name, "--trials", "4", "--seed", "5") == 0
    def strip(p):  # noqa: E306 - the worker column names the process
        return [r.split(",")[:3] + r.split(",")[4:] for r in p.read_text().splitlines()]
    assert strip(tmp_path / "x" / "trials.csv") == strip(tmp_path / "y" / "trials.csv")


def test_local_workers_share_one_study(scene, tmp_path):
    assert _tune(scene, tmp_path / "w", "--trials", "4", "--workers", "2") == 0
    rows = (tmp_path / "w" / "trials.csv").read_text().splitlines()[1:]
    assert len(rows) == 4
    assert len({r.split(",")[3] for r in rows}) == 2  # two processes ran them
    best = min(rows, key=lambda r: float(r.split(",")[1]))
    assert f"(trial #{best.split(',')[0]})" in (tmp_path / "w" / "best.yaml").read_text()


def test_objective_definition():
    m = {"filtered_all": {"horizontal_m": {"median": 0.1}}, "nees_horizontal": {"mean": 2.0},
         "availability": {"fraction": 0.9}}
    assert objective_from_metrics(m) == pytest.approx(0.1 + 0.5 * 0.1)
    m["nees_horizontal"]["mean"] = 2.0 * 2.718281828459045
    assert objective_from_metrics(m) == pytest.approx(0.1 + 0.05 + 0.05)
    assert params_to_filter({"gate_nines": 3.0})["gate_probability"] == pytest.approx(0.999)


# -- scale-out: two worker processes on one PostgreSQL study -----------------------------------

def _pg_bindir() -> Path | None:
    found = shutil.which("initdb")
    if found:
        return Path(found).resolve().parent
    cands = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"),
                   key=lambda p: int(p.split("/")[4]) if p.split("/")[4].isdigit() else 0)
    return Path(cands[-1]).parent if cands else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def postgres():
    """A throw-away PostgreSQL server on a free local port; always stopped."""
    bindir = _pg_bindir()
    if bindir is None:
        pytest.fail("PostgreSQL not installed (initdb not found): ./dev.sh test installs the "
                    "Debian package postgresql")
    base = Path(tempfile.mkdtemp(prefix="vispos-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:  # initdb/postgres refuse to run as root
        shutil.chown(base, "postgres")
        as_user = ["runuser", "-u", "postgres", "--"]
    data, port = base / "data", _free_port()
    subprocess.run([*as_user, str(bindir / "initdb"), "-D", str(data), "-A", "trust", "-U",
                    "vispos", "--no-sync"], check=True, capture_output=True, timeout=120)
    ctl = [*as_user, str(bindir / "pg_ctl"), "-D", str(data)]
    subprocess.run([*ctl, "-l", str(base / "log"), "-w", "-t", "60", "-o",
                    f"-p {port} -k {base} -c listen_addresses=127.0.0.1 -c fsync=off", "start"],
                   check=True, capture_output=True, timeout=90)
    try:
        yield f"postgresql://vispos@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*ctl, "-m", "immediate", "-w", "stop"], capture_output=True, timeout=60)
        shutil.rmtree(base, ignore_errors=True)


def test_two_workers_share_one_postgres_study(scene, postgres, tmp_path):
    import optuna

    _, fixes, truth, poor = scene
    common = [sys.executable, "-m", "vispos.cli", "tune", "--config", str(poor), "--fixes",
              str(fixes), "--truth", str(truth), "--storage", postgres, "--study-name", "shared",
              "--quiet"]
    procs = [subprocess.Popen([*common, "--trials", "3", "--worker-index", str(k), "--out",
                               str(tmp_path / f"w{k}")], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for k in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=300)
        assert p.returncode == 0, err
    study = optuna.load_study(study_name="shared", storage=postgres)
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    assert len(done) == 6
    workers = {t.user_attrs["worker"] for t in done}
    assert len(workers) == 2  # both processes ran trials of the one study
    # collect: write the study's best without running trials
    assert main([*common[3:], "--trials", "0", "--out", str(tmp_path / "best")]) == 0
    best = load_config(tmp_path / "best" / "best.yaml")
    want = params_to_filter(study.best_params)
    for k, v in want.items():
        assert getattr(best.filter, k) == v
    assert study.best_value == min(t.value for t in done)
    # and each worker saw the other's trials: the later one's trials.csv lists all six
    counts = [len((tmp_path / f"w{k}" / "trials.csv").read_text().splitlines()) - 1
              for k in range(2)]
    assert max(counts) == 6 and min(counts) >= 3
