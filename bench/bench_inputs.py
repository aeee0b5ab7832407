"""What the recorder benches run on (bench/mcap.py, bench/live_view.py): a recording and its
config, or a scenario simulated once into a temporary recording (bench helper module)."""

from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
SAMPLE = HERE.parent / "data" / "vispos_sample_quay"
SAMPLE_CONFIG = HERE.parent / "config" / "sample_quay.yaml"


def recording_and_config(recording: str, config: str, scenario: str | None, tmp_dir: str):
    """(recording directory, Config): ``scenario`` (a built-in name or file) simulated into
    ``tmp_dir``/rec with the scenario's config, or else ``recording`` with ``config``."""
    from vispos.config import load_config

    if not scenario:
        return recording, load_config(config)
    from vispos.simulator import load_scenario, write_recording

    sc = load_scenario(scenario)
    rec = Path(tmp_dir) / "rec"
    write_recording(sc, rec, progress=None, workers=None)
    return str(rec), sc.load_rig_config()
