"""Vision: markers in camera images (detection, ROI tracking, the learned assist)."""
