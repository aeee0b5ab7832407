"""How fast ``vispos daemon`` starts: seconds to its first estimate on the wire, and the
import time of each module it loads.

    python bench/startup.py [--recording DIR] [--runs 3] [--top 25]

Each run starts ``vispos daemon --recording DIR --mavlink udp:127.0.0.1:PORT`` as a new
process and listens on PORT: the seconds from the start of the process to its first
HEARTBEAT (the daemon is up) and to its first VISION_POSITION_ESTIMATE (the first
estimate; the recording's first frames are due 0.1 s after the set-up, and the track
needs ``filter.advanced.init_min_fixes`` frames to start). Then one more run under
``python -X importtime``: the modules with the longest cumulative import time, and
whether any of the heavy optional packages a daemon does not use (onnxruntime, foxglove,
rosbags, mcap, matplotlib, PIL, pandas) was imported. Default recording: the simulated
``short`` drift (rendered on first use into a temporary folder). Run it on an idle machine:
the target is the first estimate within 3 s on 2 cores.
"""

from __future__ import annotations

import argparse
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

from daemon_run import simulated_recording, workdir

HEAVY = ("onnxruntime", "foxglove", "rosbags", "mcap", "matplotlib", "PIL", "pandas")
VPE_ID, HEARTBEAT_ID = 102, 0


def _msg_ids(data: bytes) -> list[int]:
    """MAVLink 2 message ids in a datagram (no checksum check: it is our own daemon)."""
    out, i = [], 0
    while i + 10 <= len(data):
        if data[i] != 0xFD:
            i += 1
            continue
        length, incompat = data[i + 1], data[i + 2]
        out.append(data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16)
        i += 12 + length + (13 if incompat & 1 else 0)
    return out


def one_run(rec: Path, work: Path, importtime: bool = False) -> dict:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.05)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "XDG_RUNTIME_DIR": str(work),
           "XDG_STATE_HOME": str(work / "state")}
    cmd = [sys.executable, *(["-X", "importtime"] if importtime else []), "-m", "vispos.cli",
           "daemon", "--recording", str(rec), "--loop", "--mavlink",
           f"udp:127.0.0.1:{rx.getsockname()[1]}", "--log-dir", str(work / "log"),
           "--status-file", str(work / "status.json")]
    err = (work / "stderr.txt").open("w")
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env)
    first = {}
    try:
        while time.monotonic() - t0 < 60.0 and VPE_ID not in first and proc.poll() is None:
            try:
                data = rx.recv(65535)
            except TimeoutError:
                continue
            for mid in _msg_ids(data):
                first.setdefault(mid, time.monotonic() - t0)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
        err.close()
        rx.close()
    return {"heartbeat_s": first.get(HEARTBEAT_ID), "estimate_s": first.get(VPE_ID),
            "stderr": (work / "stderr.txt").read_text()}


def import_table(stderr: str) -> list[tuple[float, float, str]]:
    """(cumulative s, self s, module) from ``-X importtime`` lines."""
    rows = []
    for line in stderr.splitlines():
        m = re.match(r"import time:\s+(\d+) \|\s+(\d+) \|(\s*)(\S+)", line)
        if m:
            rows.append((int(m.group(2)) / 1e6, int(m.group(1)) / 1e6, m.group(3)[2:] + m.group(4)))
    return rows


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", help="default: the short drift, simulated")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args()
    work = workdir()
    rec = Path(args.recording) if args.recording else simulated_recording(work, "short")
    runs = [one_run(rec, work) for _ in range(args.runs)]
    for k, r in enumerate(runs):
        print(f"run {k + 1}: first HEARTBEAT {r['heartbeat_s']:.2f} s, first estimate "
              f"{r['estimate_s']:.2f} s after the process started")
    est = [r["estimate_s"] for r in runs if r["estimate_s"] is not None]
    if est:
        print(f"first estimate: median {statistics.median(est):.2f} s, min {min(est):.2f} s, "
              f"max {max(est):.2f} s over {len(est)} runs")
    timed = one_run(rec, work, importtime=True)
    rows = import_table(timed["stderr"])
    total = sum(s for _, s, _ in rows)
    print(f"\nimports (-X importtime): {len(rows)} modules, {total:.2f} s in all "
          f"(first estimate {timed['estimate_s']:.2f} s in this slower run); the longest "
          f"cumulative, top-level packages:")
    top = sorted((r for r in rows if not r[2].startswith(" ")), reverse=True)[:args.top]
    for cum, _, name in top:
        print(f"  {cum:7.3f} s  {name}")
    names = {r[2].strip() for r in rows}
    heavy = sorted(h for h in HEAVY if any(n == h or n.startswith(h + ".") for n in names))
    print(f"heavy optional packages imported: {', '.join(heavy) or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
