"""Runtime input and output: recordings, live capture, stereo pairing, JSON Lines logs."""
