"""A left-camera recording on disk and a stop event that moves a fake clock (test helper for
the recording sources' playback: tests/test_playback.py, tests/test_daemon_parts.py)."""

from __future__ import annotations

from pathlib import Path

import cv2


def left_recording(root: Path, images: list, t0_s: float = 10.0, dt_s: float = 0.2) -> None:
    """Write a docs/formats.md recording of left images only under ``root``: ``images[k]``
    captured at ``t0_s + dt_s * k`` (s)."""
    (root / "left").mkdir()
    rows = ["index,t_left_s,t_right_s,left,right"]
    for k, img in enumerate(images):
        cv2.imwrite(str(root / "left" / f"{k}.png"), img)
        rows.append(f"{k},{t0_s + dt_s * k:.1f},,left/{k}.png,")
    (root / "frames.csv").write_text("\n".join(rows) + "\n")


class ClockStop:
    """A stop event never set, whose ``wait(d)`` moves the fake clock ``now[0]`` on by d."""

    def __init__(self, now: list[float]):
        self.now = now

    def wait(self, d: float) -> None:
        self.now[0] += d

    def is_set(self) -> bool:
        return False
