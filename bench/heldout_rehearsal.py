"""Issue 3's held-out evaluation, rehearsed on the independent renderer's sample recording.

    python bench/heldout_rehearsal.py [--variants clean,dropped,...] [--keep DIR]

The held-out scenes (another renderer, an unseen rig) are not available here. This runs
the same kinds of fault, applied to images the project did not render
(data/vispos_sample_quay; vispos/offline/degrade.py), through the project's CLI
exactly as the evaluation would: ``vispos run --recording ... --config ...`` then the
``vispos metrics`` numbers of its logs against truth.csv. Variants:

    clean    the recording as it is
    dropped  frames 6, 13, 17 taken out (index gaps: 1 s at 2 fps)
    dropped2 frames 6, 7, 13, 14, 17, 18 taken out (two at a time: 1.5 s gaps)
    skew     pairs 3, 10, 21: the right image is the previous trigger's (0.5 s earlier, with its
             own stamp; that previous pair taken out): the pairing must refuse it
    skewlie  the same pairs skewed, but stamped as if simultaneous (a driver that stamps the
             pair once): only the images show it, beyond the held-out kinds (not in "all")
    stamp60  every 3rd right image stamped 60 ms late, the images simultaneous: a timestamp
             error, beyond the held-out kinds (not in "all")
    decoys   drawn into both images (blurred, with the image's noise): a phantom copy of
             mapped id 4, an unmapped id, mapped id 3 at the wrong size (0.40 m)
    yawed    the camera turned 20 deg in the body (config mount and truth rewritten)
    all      every held-out kind at once (all of the above but skewlie and stamp60)

A variant may also join kinds with '+' (``--variants decoys+skew``).

each unaided and aided (an attitude.csv from the truth with AHRS errors: 0.2 deg white and
0.3 deg slow tilt noise, gyro biases 0.05-0.1 deg/s, a compass 5 deg off). Per row: frames
processed, ok outputs, availability (ok outputs / frames; the issue: >= 0.90), median
horizontal error per range bin (cm; aided targets 2 / 4 / 15, unaided 1.25 x the slice's:
3.75 / 10 / 31.25), mean horizontal NEES (2 = consistent; held-out aided target [1, 6]),
outputs > 50 cm off and (in brackets) outside their own 99.9 % ellipse (must be 0),
the last reset_counter, and the fixes kept out before the filter, per check. Nothing is asserted
here (tests/test_heldout_rehearsal.py asserts the targets on the ``all`` variant). The
sample has 24 frames at 2 fps: its medians rest on a few outputs per bin.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SAMPLE = Path(__file__).resolve().parents[1] / "data" / "vispos_sample_quay"


def _cm(v) -> str:
    return "-" if v is None else f"{100.0 * v:.1f}"


def row(variant: str, mode: str, m: dict) -> str:
    from vispos.offline.degrade import TARGETS_CM

    bins = [m["filtered_by_range"][b]["horizontal_m"]["median"] for b in ("< 4 m", "4-7 m", "7-12 m")]
    marks = ["!" if v is not None and 100.0 * v > t else " " for v, t in zip(bins, TARGETS_CM[mode], strict=True)]
    o = m["outliers_0_5m"]
    nees = m["nees_horizontal"]["mean"]
    nees_s = "-" if nees is None else f"{nees:.2f}"
    checks = ", ".join(f"{k} {v}" for k, v in sorted(m["check_rejections"].items())) or "-"
    return (f"{variant:8} {mode:8} {m['frames']:6d} {m['availability']['ok_outputs']:4d} "
            f"{m['availability']['fraction']:6.3f} "
            + " ".join(f"{_cm(v):>6}{k}" for v, k in zip(bins, marks, strict=True))
            + f" {nees_s:>6} {o['count']:4d}({o['outside_own_99_9_ellipse']})"
            f" {m['resets']:6d}  {checks}")


def main() -> int:
    from vispos.offline.degrade import VARIANTS, rehearse

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated (default: all)")
    ap.add_argument("--keep", metavar="DIR", help="build the variants and logs here (default: a temp dir)")
    ap.add_argument("--sample", default=str(SAMPLE), help="the recording (default: data/vispos_sample_quay)")
    args = ap.parse_args()
    names = [v for v in args.variants.split(",") if v]
    tmp = None if args.keep else tempfile.TemporaryDirectory()
    work = Path(args.keep or tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    print(f"held-out rehearsal on {args.sample}")
    print(f"{'variant':8} {'mode':8} {'frames':>6} {'ok':>4} {'avail':>6} {'<4 m':>7} {'4-7 m':>7} "
          f"{'7-12 m':>7} {'NEES':>6} >50cm  resets  fixes kept out by a check")
    t0 = time.time()
    for v in names:
        for mode in ("unaided", "aided"):
            print(row(v, mode, rehearse(v, mode == "aided", work / v, Path(args.sample))), flush=True)
    from vispos.offline.degrade import TARGETS_CM

    print(f"{len(names)} variants in {time.time() - t0:.0f} s; medians in cm, '!' above the target "
          f"(aided {TARGETS_CM['aided']}, unaided {TARGETS_CM['unaided']})")
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
