"""Shared by bench/soak.py and bench/throughput.py: run `vispos daemon` as a subprocess
on a simulated recording re-timed to a given camera rate, looping, and sample its status
and memory."""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import yaml

VISPOS = [sys.executable, "-m", "vispos.cli"]


def simulated_recording(work: Path, scenario: str = "short") -> Path:
    out = work / f"sim_{scenario}"
    if not (out / "frames.csv").is_file():
        subprocess.run([*VISPOS, "simulate", "--scenario", scenario, "--quiet", str(out)],
                       check=True)
    return out


def raw_images(rec: Path, work: Path) -> Path:
    """``rec`` with its images as uncompressed PGM: a camera delivers raw Mono8 frames,
    so the bench should not charge the daemon for PNG decoding (~40 ms a frame here)."""
    import cv2

    out = work / f"{rec.name}_pgm"
    if (out / "frames.csv").is_file():
        return out
    out.mkdir(parents=True)
    (out / "rig.json").write_text((rec / "rig.json").read_text())
    if (rec / "attitude.csv").is_file():
        (out / "attitude.csv").write_text((rec / "attitude.csv").read_text())
    with (rec / "frames.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        for side in ("left", "right"):
            if r[side]:
                rel = str(Path(r[side]).with_suffix(".pgm"))
                (out / rel).parent.mkdir(exist_ok=True)
                cv2.imwrite(str(out / rel), cv2.imread(str(rec / r[side]), cv2.IMREAD_GRAYSCALE))
                r[side] = rel
    _write_rows(out / "frames.csv", rows)
    return out


def _write_rows(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def retimed(rec: Path, fps: float, work: Path) -> Path:
    """``rec`` as raw images (linked, not copied) with frames ``1/fps`` s apart."""
    rec = raw_images(rec, work)
    out = work / f"{rec.name}_{fps:g}fps"
    out.mkdir(parents=True, exist_ok=True)
    for side in ("left", "right"):
        if not (out / side).exists():
            (out / side).symlink_to((rec / side).resolve())
    for name in ("rig.json",):
        (out / name).write_text((rec / name).read_text())
    with (rec / "frames.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    t0 = float(rows[0]["t_left_s"])
    dt = (float(rows[-1]["t_left_s"]) - t0) / max(len(rows) - 1, 1)
    for i, r in enumerate(rows):
        r["t_left_s"] = f"{i / fps:.6f}"
        r["t_right_s"] = f"{i / fps:.6f}" if r["t_right_s"] else ""
    _write_rows(out / "frames.csv", rows)
    if (rec / "attitude.csv").is_file() and dt > 0:
        # the autopilot's samples on the same new clock (time stretched like the frames',
        # rates scaled to match)
        k = 1.0 / (fps * dt)
        with (rec / "attitude.csv").open() as fh:
            att = list(csv.DictReader(fh))
        for a in att:
            a["t_s"] = f"{(float(a['t_s']) - t0) * k:.6f}"
            for c in ("rollspeed_radps", "pitchspeed_radps", "yawspeed_radps"):
                a[c] = f"{float(a[c]) / k:.9g}"
        _write_rows(out / "attitude.csv", att)
    return out


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class DaemonRun:
    """``vispos daemon`` on ``rec`` (both sides, looping), MAVLink to a local sink."""

    def __init__(self, rec: Path, work: Path, vision_threads: int = 1, daemon_extra: dict | None = None,
                 nmea: bool = False, nmea_url: str | None = None, config_extra: dict | None = None):
        from vispos.rig_json import config_from_rig_json

        self.work = work
        self.sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sink.bind(("127.0.0.1", 0))
        self.sink.setblocking(False)
        port = self.sink.getsockname()[1]
        d = {"sources": {"left": {"kind": "recording", "location": str(rec), "loop": True},
                         "right": {"kind": "recording", "location": str(rec), "loop": True}},
             "vision_threads": vision_threads,
             "logs": {"dir": str(work / "logs")}, "status_file": str(work / "status.json")}
        for k, v in (daemon_extra or {}).items():
            d[k] = {**d[k], **v} if isinstance(v, dict) and isinstance(d.get(k), dict) else v
        outputs: dict = {"mavlink": {"url": f"udp:127.0.0.1:{port}"}}
        if nmea:  # a second sink: NMEA sentences as a GPS would send them
            self.nmea_sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.nmea_sink.bind(("127.0.0.1", 0))
            self.nmea_sink.setblocking(False)
            outputs["nmea"] = {"enabled": True,
                               "url": f"udp:127.0.0.1:{self.nmea_sink.getsockname()[1]}"}
        elif nmea_url:  # NMEA to a URL the caller reads (a tcp-server: its clients)
            outputs["nmea"] = {"enabled": True, "url": nmea_url}
        cfg = config_from_rig_json(json.loads((rec / "rig.json").read_text()),
                                   base={**(config_extra or {}), "daemon": d, "outputs": outputs})
        self.cfg_path = work / "daemon.yaml"
        self.cfg_path.write_text(yaml.safe_dump(cfg.model_dump(mode="json", exclude_none=True)))
        self.out = (work / "daemon.out").open("w")
        self.proc = subprocess.Popen([*VISPOS, "daemon", "--config", str(self.cfg_path)],
                                     stdout=self.out, stderr=subprocess.STDOUT,
                                     env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.messages = 0

    def drain(self) -> None:
        while True:
            try:
                self.sink.recv(65535)
                self.messages += 1
            except BlockingIOError:
                break
        sink = getattr(self, "nmea_sink", None)
        while sink is not None:
            try:
                sink.recv(65535)
                self.nmea_datagrams = getattr(self, "nmea_datagrams", 0) + 1
            except BlockingIOError:
                return

    def status(self) -> dict | None:
        try:
            return json.loads((self.work / "status.json").read_text())
        except (OSError, ValueError):
            return None

    def wait_ready(self, timeout_s: float = 90.0) -> dict:
        end = time.time() + timeout_s
        while time.time() < end:
            self.drain()
            s = self.status()
            if s and s["frames"]["stereo"] > 0:
                return s
            if self.proc.poll() is not None:
                raise SystemExit(f"daemon exited: {(self.work / 'daemon.out').read_text()[-2000:]}")
            time.sleep(0.2)
        raise SystemExit("daemon did not start")

    def sleep(self, seconds: float) -> None:
        end = time.time() + seconds
        while time.time() < end:
            self.drain()
            time.sleep(0.05)

    def stop(self) -> tuple[int, float]:
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        rc = self.proc.wait(timeout=30)
        self.out.close()
        self.sink.close()
        return rc, time.monotonic() - t0


def counts(s: dict) -> dict:
    """Frames read and every way one was lost, from a status (camera counts are per
    camera: the mean of the two)."""
    cams = list(s["cameras"].values())
    return {"camera_frames": sum(c["frames"] for c in cams) / len(cams),
            "queue_dropped": sum(c["dropped"] for c in cams) / len(cams),
            "late_skipped": sum(c["skipped_late"] for c in cams) / len(cams),
            "overload_dropped": s["frames"]["dropped_overload"],
            "pairs": s["frames"]["stereo"] + s["frames"]["mono_left"] + s["frames"]["mono_right"],
            "stereo": s["frames"]["stereo"],
            "mono": s["frames"]["mono_left"] + s["frames"]["mono_right"],
            "estimates": s["filter"]["estimates"],
            "sent": sum(o["sent"] for o in s["outputs"].values()),
            "stale": sum(o["withheld_reasons"].get("stale", 0) for o in s["outputs"].values())}


def workdir() -> Path:
    return Path(tempfile.mkdtemp(prefix="vispos_bench_"))
