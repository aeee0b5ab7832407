"""Packaged model files (the learned marker detector: ``marker_heatmap.onnx``,
made by ``tools/train_detector.py``)."""
