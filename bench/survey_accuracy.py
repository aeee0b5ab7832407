"""Survey accuracy: the marker map fitted from a short simulated quay recording (four markers
at known positions, tests/setup_sim.py) against the truth, and the independent sample
recording's map checked against its rig.json.

    .venv/bin/python bench/survey_accuracy.py
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from setup_sim import QUAY_MARKERS, quay_config_dict, quay_recording  # noqa: E402

from vispos.cli import main  # noqa: E402


class _Factory:
    def __init__(self, root: Path):
        self.root = root

    def mktemp(self, name: str) -> Path:
        p = self.root / name
        p.mkdir()
        return p


def run() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        rec = quay_recording(_Factory(d))
        cfg = d / "quay.yaml"
        cfg.write_text(yaml.safe_dump(quay_config_dict(), sort_keys=False))
        main(["survey", "--config", str(cfg), "--recording", str(rec), "--origin", "1",
              "--out", str(d / "map.yaml"), "--quiet"])
        rep = json.loads((d / "map.json").read_text())
        truth = {i: np.array(c) for i, c, _ in QUAY_MARKERS}
        for m in rep["markers"]:
            err = np.linalg.norm(np.array(m["center_ned_m"]) - truth[m["id"]])
            print(f"simulated quay: marker {m['id']} error {err * 1000:.1f} mm "
                  f"(1-sigma {m['sigma_m'] * 1000:.1f} mm, {m['views']} views)")
        sample = ROOT / "data" / "vispos_sample_quay"
        print("independent sample recording, map of rig.json checked:")
        main(["survey", "--config", str(sample / "rig.json"), "--recording", str(sample), "--check",
              "--tolerance-m", "0.01", "--quiet"])


if __name__ == "__main__":
    run()
