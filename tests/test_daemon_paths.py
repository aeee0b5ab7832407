"""`vispos daemon --recording DIR [--loop]` and the default paths a user can write.

The service's paths (/run/vispos, /var/log/vispos, /var/lib/vispos) are made writable
by ``can_create`` being patched to refuse them, as for a user who is not root; the user's
paths go to a temporary XDG_RUNTIME_DIR / XDG_STATE_HOME.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import test_daemon  # its fixture: a simulated short recording
import test_mavlink as tm  # the independent decoder (node-mavlink)

import vispos.daemon.config as dc
from vispos.cli import main
from vispos.cli.daemon import _config_and_daemon
from vispos.cli.status import default_status_file

node_decoder = tm.node_decoder  # the fixtures, shared
short_rec = test_daemon.short_rec


@pytest.fixture
def not_root(tmp_path, monkeypatch):
    real = dc.can_create
    monkeypatch.setattr(dc, "can_create", lambda p: not str(p).startswith(("/run", "/var"))
                        and real(p))
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    (tmp_path / "run").mkdir()
    return tmp_path


def _daemon_config(**kw) -> dc.DaemonConfig:
    return dc.DaemonConfig(sources={"left": {"kind": "device", "location": 0}}, **kw)


def test_service_defaults_move_to_the_users_paths_and_say_so(not_root):
    d, notes = dc.usable_paths(_daemon_config(record={"enabled": True}))
    assert d.status_file == str(not_root / "run" / "vispos" / "status.json")
    assert d.logs.dir == str(not_root / "state" / "vispos" / "log")
    assert d.record.dir == str(not_root / "state" / "vispos" / "recordings")
    assert len(notes) == 3
    assert notes[0].startswith("daemon.status_file: /run/vispos/status.json is not writable")
    assert notes[0].endswith(f"using {d.status_file}")


def test_paths_given_are_kept_even_where_they_cannot_be_written(not_root):
    given = _daemon_config(status_file="/run/other/status.json", logs={"dir": "/var/log/x"})
    d, notes = dc.usable_paths(given)
    assert (d.status_file, d.logs.dir, notes) == ("/run/other/status.json", "/var/log/x", [])


def test_a_writable_service_path_is_kept(tmp_path, monkeypatch):
    monkeypatch.setattr(dc, "can_create", lambda p: True)
    d, notes = dc.usable_paths(_daemon_config())
    assert (d.status_file, d.logs.dir, notes) == (dc.SERVICE_STATUS_FILE, dc.SERVICE_LOG_DIR, [])


def test_vispos_status_finds_the_users_status_file(not_root, capsys, monkeypatch):
    # the machine's own /run/vispos (a service running here, or run before) is not this test's:
    # the service's candidate is a path that is not there and cannot be made
    service = not_root / "service" / "vispos" / "status.json"
    real = dc.can_create
    monkeypatch.setattr(dc, "status_file_candidates", lambda: [service, dc.user_status_file()])
    monkeypatch.setattr(dc, "can_create", lambda p: not str(p).startswith(str(service.parent)) and real(p))
    user = not_root / "run" / "vispos" / "status.json"
    assert default_status_file() == user  # nothing written yet: where this user's would be
    user.parent.mkdir(parents=True)
    user.write_text(json.dumps({"state": "stopped", "pid": 1, "updated_unix_s": 0.0}))
    assert default_status_file() == user
    assert main(["status", "--json"]) == 1  # found, and stopped
    assert json.loads(capsys.readouterr().out)["status_file"] == str(user)


def test_recording_replaces_the_sources_and_loop_needs_it(tmp_path, sample_quay):
    from types import SimpleNamespace

    args = SimpleNamespace(recording=str(sample_quay), loop="bounce", config=None)
    cfg, d, source = _config_and_daemon(args)
    assert source == str(Path(sample_quay).resolve() / "rig.json")
    for side in (d.sources.left, d.sources.right):
        assert (side.kind, side.location, side.loop) == ("recording",
                                                         str(Path(sample_quay).resolve()), True)
    assert main(["daemon", "--config", str(tmp_path / "x.yaml"), "--loop"]) == 2
    assert main(["daemon", "--recording", str(tmp_path)]) == 2  # no rig.json, no --config


def test_a_directory_that_is_not_a_recording_is_one_error_line(tmp_path, sample_quay, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["daemon", "--recording", str(empty), "--config",
                 str(Path(sample_quay) / "rig.json")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vispos: error: --recording:")


def test_a_looping_recording_is_a_new_stretch_of_time_on_the_wire(tmp_path, short_rec,
                                                                  node_decoder):
    """`vispos daemon --recording --loop restart` into a UDP socket, through two loop restarts
    (the filter re-initialises: reset_counter 2): every VISION_POSITION_ESTIMATE, decoded
    by node-mavlink, is later than the one before and not later than its arrival (usec is
    UNIX time here: no TIMESYNC answers). A causal check, not a timing one."""
    import os
    import signal
    import socket
    import subprocess
    import sys
    import time

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.2)
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1",
           "XDG_RUNTIME_DIR": str(tmp_path), "XDG_STATE_HOME": str(tmp_path / "state")}
    log = tmp_path / "daemon.out"
    with log.open("w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "vispos.cli", "daemon", "--recording",
                                 str(short_rec), "--loop", "restart", "--mavlink",
                                 f"udp:127.0.0.1:{rx.getsockname()[1]}",
                                 "--log-dir", str(tmp_path / "log"),
                                 "--status-file", str(tmp_path / "status.json")],
                                stdout=out, stderr=subprocess.STDOUT, env=env)
    got: list[tuple[float, bytes]] = []
    try:
        end = time.time() + 120.0
        while time.time() < end and proc.poll() is None:
            try:
                data = rx.recv(65535)
            except TimeoutError:
                continue
            got.append((time.time(), data))
            if len(got) % 20 == 0:  # the last 20 datagrams, in one decoder call
                batch = b"".join(d for _, d in got[-20:])
                if any(m["name"] == "VISION_POSITION_ESTIMATE"
                       and m["fields"]["reset_counter"] >= 2
                       for m in tm.decode_ok(node_decoder, batch, tmp_path)):
                    break
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(20)
        rx.close()
    assert proc.returncode == 0, log.read_text()[-2000:]
    # one packet per datagram: all of them decoded in one call, in arrival order (a decoder
    # process per datagram took minutes)
    messages = tm.decode_ok(node_decoder, b"".join(data for _, data in got), tmp_path)
    assert len(messages) == len(got), (len(messages), len(got))
    vpes = [(m["fields"]["usec"], m["fields"]["reset_counter"], arrival_s)
            for (arrival_s, _), m in zip(got, messages, strict=True)
            if m["name"] == "VISION_POSITION_ESTIMATE"]
    assert max(r for _, r, _ in vpes) >= 2, log.read_text()[-2000:]
    usecs = [u for u, _, _ in vpes]
    assert all(b > a for a, b in zip(usecs, usecs[1:], strict=False))
    assert all(u / 1e6 <= arrival_s + 0.001 for u, _, arrival_s in vpes)
    assert (tmp_path / "status.json").is_file()
