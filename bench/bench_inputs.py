"""What the benches run on and measure against (bench helper module): a recording and its
config, or a scenario simulated once into a temporary recording (bench/mcap.py,
bench/live_view.py); bare ArUco detection, the reference the speed benches divide by
(bench/pipeline.py, bench/throughput.py, bench/tracking.py)."""

from __future__ import annotations

from collections.abc import Callable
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


def bare_aruco(cfg):
    """OpenCV's ``ArucoDetector`` for the config's dictionary with its default parameters:
    bare detection, no refinement, no map."""
    import cv2

    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(
        getattr(cv2.aruco, cfg.aruco.dictionary)), cv2.aruco.DetectorParameters())


def bare_stereo_detect(cfg) -> Callable[[object], None]:
    """A call running bare ``detectMarkers(left) + detectMarkers(right)`` (:func:`bare_aruco`)
    on a frame (a ``StereoFrame``; the right image where it has one)."""
    det = bare_aruco(cfg)

    def detect(f) -> None:
        det.detectMarkers(f.left)
        if f.right is not None:
            det.detectMarkers(f.right)
    return detect
