"""bench/heading_floor.py's reference heading filter: a constant-yaw-rate Kalman filter and its
Rauch-Tung-Striebel smoother, checked against headings whose truth is known. No timing."""

from __future__ import annotations

import math

import numpy as np


def test_exact_headings_of_a_steady_turn_are_followed(repo_script):
    t = np.arange(0.0, 10.0, 0.2)
    truth = 0.3 + 0.05 * t  # rad: a steady 2.9 deg/s turn, in the filter's own model
    filt, smooth = repo_script("bench/heading_floor.py").heading_filter(t, truth, np.full(t.size, 1e-10), 0.01)
    assert np.abs(filt - truth).max() < 1e-6
    assert np.abs(smooth - truth).max() < 1e-6


def test_noisy_headings_the_smoother_beats_the_filter_and_both_the_frames(repo_script):
    rng = np.random.default_rng(24)
    t = np.arange(0.0, 20.0, 0.2)
    truth = np.full(t.size, 0.5)
    sigma = math.radians(2.5)
    errs = {"frames": [], "filter": [], "smoother": []}
    for _ in range(20):
        z = truth + sigma * rng.standard_normal(t.size)
        filt, smooth = repo_script("bench/heading_floor.py").heading_filter(t, z, np.full(t.size, sigma ** 2), 0.01)
        for k, v in (("frames", z), ("filter", filt), ("smoother", smooth)):
            errs[k].append(np.sqrt(np.mean((v[10:] - truth[10:]) ** 2)))
    frames, filt, smooth = (float(np.median(errs[k])) for k in ("frames", "filter", "smoother"))
    # a steady heading: averaging takes the frames' 2.5 deg down, the smoother (both sides) more
    assert filt < 0.5 * frames
    assert smooth < filt
