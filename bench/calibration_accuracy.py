"""Simulated calibration accuracy: render chessboard pairs through the thesis rig (the
tests' independent ray-caster), run `vispos calibrate`, print calibrated vs true values,
then process a short simulated quay recording with the true and the calibrated config.

    .venv/bin/python bench/calibration_accuracy.py [N_PAIRS]
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from setup_sim import quay_config_dict, quay_recording, write_calibration_set  # noqa: E402

from vispos.cli import main  # noqa: E402
from vispos.config import config_from_dict, load_config  # noqa: E402
from vispos.io.sources import RecordingSource, read_truth  # noqa: E402
from vispos.pipeline import Pipeline  # noqa: E402


class _Factory:
    def __init__(self, root: Path):
        self.root = root

    def mktemp(self, name: str) -> Path:
        p = self.root / name
        p.mkdir()
        return p


def stereo_errors(cfg, rec: Path) -> np.ndarray:
    truth = read_truth(rec / "truth.csv")
    src = RecordingSource(rec)
    res = Pipeline(cfg, None).run(src, src.attitude())
    e = []
    for f in res.fixes:
        if f.method == "stereo":
            i = np.argmin(np.abs(truth[:, 0] - f.t_s))
            e.append(np.linalg.norm(np.asarray(f.p_ned_m[:2]) - truth[i, 1:3]))
    return np.array(e)


def main_() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 10
    true_cfg = config_from_dict(quay_config_dict())
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        write_calibration_set(true_cfg, d, n=n, seed=1)
        (d / "base.yaml").write_text(yaml.safe_dump(quay_config_dict(), sort_keys=False))
        main(["calibrate", "--left", str(d / "left"), "--right", str(d / "right"), "--board",
              "chessboard:9x6:0.1", "--out", str(d / "cal.yaml"), "--config", str(d / "base.yaml"),
              "--quiet"])
        cal = load_config(d / "cal.yaml")
        rep = json.loads((d / "cal_report.json").read_text())
        for side in ("left", "right"):
            K, Kt = np.array(getattr(cal.cameras, side).K), np.array(getattr(true_cfg.cameras, side).K)
            print(f"{side}: fx {K[0, 0]:.2f} (true {Kt[0, 0]:.1f}, {100 * (K[0, 0] / Kt[0, 0] - 1):+.3f} %), "
                  f"fy {K[1, 1]:.2f} ({100 * (K[1, 1] / Kt[1, 1] - 1):+.3f} %), "
                  f"cx {K[0, 2]:.2f} ({Kt[0, 2]}), cy {K[1, 2]:.2f} ({Kt[1, 2]})")
        b, bt = np.linalg.norm(cal.stereo.T_m), np.linalg.norm(true_cfg.stereo.T_m)
        print(f"baseline {b * 1000:.2f} mm (true {bt * 1000:.1f} mm, {1000 * (b - bt):+.2f} mm); "
              f"stereo RMS {rep['rms_stereo_px']:.3f} px; rectification {rep['rectification_rms_px']:.3f} px")
        rec = quay_recording(_Factory(d))
        et, ec = stereo_errors(true_cfg, rec), stereo_errors(cal, rec)
        print(f"stereo fixes, horizontal error: true config median {100 * np.median(et):.2f} cm "
              f"(n={len(et)}), calibrated config median {100 * np.median(ec):.2f} cm (n={len(ec)})")


if __name__ == "__main__":
    main_()
