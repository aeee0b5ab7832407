"""Start fast: what each command imports (``python -X importtime`` names every module a
process loaded). The daemon needs OpenCV, numpy and the filter (scipy); it must
not pay for the optional writers and the learned detector it does not use, and the
commands people type to look (``vispos --help``, ``vispos status``) load no OpenCV, scipy
or filter at all. Times are measured by bench/startup.py, not asserted here."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import test_daemon  # its fixture: a simulated short recording

short_rec = test_daemon.short_rec

# optional packages: MCAP / ROS 2 bag writers, the learned detector, plotting
HEAVY = ("onnxruntime", "foxglove", "rosbags", "mcap", "matplotlib", "PIL", "pandas")


def _imported(args: list[str], tmp_path, ok: tuple[int, ...] = (0,)) -> set[str]:
    env = {**os.environ, "XDG_RUNTIME_DIR": str(tmp_path), "XDG_STATE_HOME": str(tmp_path / "s")}
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "vispos.cli", *args],
                          capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode in ok, proc.stderr[-2000:]
    return {m.group(1) for m in re.finditer(r"^import time:.*\|\s*(\S+)\s*$", proc.stderr,
                                             re.MULTILINE)}


def _has(names: set[str], package: str) -> bool:
    return any(n == package or n.startswith(package + ".") for n in names)


def test_the_daemon_imports_nothing_it_does_not_use(short_rec, tmp_path):
    """A whole daemon run (the short recording played to its end, MAVLink to a closed UDP
    port): the pipeline, filter and bridge are loaded, no optional package is."""
    names = _imported(["daemon", "--recording", str(short_rec), "--mavlink", "udp:127.0.0.1:9",
                       "--log-dir", str(tmp_path / "log"),
                       "--status-file", str(tmp_path / "status.json")], tmp_path)
    assert {"cv2", "vispos.filters.ekf", "vispos.bridges.mavlink"} <= names  # it did run
    assert [h for h in HEAVY if _has(names, h)] == []


def test_looking_commands_load_no_opencv_and_no_filter(tmp_path):
    for args in (["--help"], ["daemon", "--help"], ["status", "--json"]):
        names = _imported(args, tmp_path, ok=(0, 1))  # status: 1, no daemon running
        assert [p for p in ("cv2", "scipy", "filterpy", *HEAVY) if _has(names, p)] == [], args
