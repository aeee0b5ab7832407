"""The learned detector's network under onnxruntime session options, one core.

    python bench/onnx_options.py [--repeats R]

Times ``session.run`` of the packaged model (vispos/models/marker_heatmap.onnx) on a
1280x1024 frame's input (:func:`vispos.vision.learned.network_input`, a seeded noise image:
the cost of a convolutional network does not depend on what it sees) with one intra- and
inter-op thread, per graph optimisation level, interleaved, and checks that every level
gives the same maps (to 1e-4). Prints the median and fastest ms per call per level and
the input preparation's.
"""

from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np


def main() -> None:
    import onnxruntime as ort

    from vispos.vision.learned import builtin_model_path, network_input

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    args = ap.parse_args()
    cv2.setNumThreads(1)
    img = np.random.default_rng(0).integers(0, 256, (1024, 1280), dtype=np.uint8)
    levels = {"disable_all": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
              "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
              "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
              "all (default, vispos)": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}
    sessions = {}
    for name, level in levels.items():
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        so.graph_optimization_level = level
        sessions[name] = ort.InferenceSession(str(builtin_model_path()), so,
                                              providers=["CPUExecutionProvider"])
    x = network_input(img)
    feed = {sessions["basic"].get_inputs()[0].name: x}
    ref = sessions["disable_all"].run(None, feed)[0]
    times = {k: [] for k in sessions}
    t_in = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        network_input(img)
        t_in.append(time.perf_counter() - t0)
        for name, s in sessions.items():
            t0 = time.perf_counter()
            out = s.run(None, feed)[0]
            times[name].append(time.perf_counter() - t0)
            if not np.allclose(out, ref, atol=1e-4):
                raise SystemExit(f"{name}: maps differ from disable_all's")
    print(f"onnxruntime {ort.__version__}, one thread, {args.repeats} interleaved calls; "
          f"input {1000 * statistics.median(t_in):.2f} ms (median)")
    for name, v in times.items():
        print(f"  {name:24} median {1000 * statistics.median(v):6.2f} ms   fastest {1000 * min(v):6.2f} ms")


if __name__ == "__main__":
    main()
