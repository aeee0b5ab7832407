"""Fixes: per-marker stereo and mono fixes and the multi-marker pose, with their covariances and consistency checks."""
