"""Setting up a vessel: camera calibration, marker sheets, quay survey, pre-departure check, single-image detection."""
