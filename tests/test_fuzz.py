"""Property-based fuzzing of the inputs we parse (issue 25): each parser, given mutated or
random input, either returns or raises our one-line error (VisposError); never another
exception (a Python traceback for the user). Seeded (``derandomize``): the same inputs on
every run; bench/fuzz.py runs the same properties for longer.

Each property starts from a valid input of the repository (data/vispos_sample_quay) and
mutates it the way a damaged file or a hostile sender would: keys deleted, values replaced
by other JSON types, numbers by NaN / inf / huge ones, lists truncated or nested, text
lines cut and garbled, bytes split at random boundaries.
"""

from __future__ import annotations

import copy
import json
import math
import os
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vispos.errors import VisposError

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "data" / "vispos_sample_quay"
RIG = json.loads((SAMPLE / "rig.json").read_text())
# bench/fuzz.py sets these to run the same properties longer, with fresh random inputs
EXAMPLES = int(os.environ.get("VISPOS_FUZZ_EXAMPLES", "150"))
FUZZ = settings(derandomize=os.environ.get("VISPOS_FUZZ_RANDOM") != "1", max_examples=EXAMPLES,
                deadline=int(os.environ["VISPOS_FUZZ_DEADLINE_MS"]) if "VISPOS_FUZZ_DEADLINE_MS" in os.environ
                else None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

# JSON values a mutation may put anywhere
LEAF = st.one_of(st.none(), st.booleans(), st.integers(-10**12, 10**12),
                 st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                 st.sampled_from([float("nan"), float("inf"), -1e308, 1e308, 0, -1, "", "NaN"]))
VALUE = st.recursive(LEAF, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=6), c,
                                                                               max_size=3), max_leaves=8)


def _paths(node, prefix=()):
    """Every path (tuple of keys / indices) into a JSON tree."""
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, (*prefix, i))


@st.composite
def mutated(draw, base):
    """``base`` with 1-4 mutations: a value replaced, a key deleted, a list cut."""
    doc = copy.deepcopy(base)
    for _ in range(draw(st.integers(1, 4))):
        paths = [p for p in _paths(doc) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = doc
        for k in path[:-1]:
            parent = parent[k]
        how = draw(st.sampled_from(["replace", "delete", "cut"]))
        if how == "delete" or (how == "cut" and not isinstance(parent[path[-1]], list)):
            if isinstance(parent, dict):
                del parent[path[-1]]
            else:
                parent[path[-1]] = draw(VALUE)
        elif how == "cut":
            parent[path[-1]] = parent[path[-1]][:draw(st.integers(0, 2))]
        else:
            parent[path[-1]] = draw(VALUE)
    return doc


@FUZZ
@given(mutated(RIG))
def test_a_mutated_rig_json_gives_a_config_or_our_error(rig):
    from vispos.rig_json import config_from_rig_json

    try:
        config_from_rig_json(rig, "rig.json")
    except VisposError:
        pass


@FUZZ
@given(st.one_of(VALUE, st.lists(VALUE, max_size=3)))
def test_a_rig_json_of_any_shape_gives_a_config_or_our_error(doc):
    from vispos.rig_json import config_from_rig_json

    try:
        config_from_rig_json(doc, "rig.json")
    except VisposError:
        pass


def _config_doc() -> dict:
    import yaml

    return yaml.safe_load((ROOT / "config" / "sample_quay.yaml").read_text())


@FUZZ
@given(mutated(_config_doc()))
def test_a_mutated_config_gives_a_config_or_our_error(doc):
    """And a config that loads describes a rig with finite numbers (a NaN rotation or
    camera matrix once passed validation and made every fix NaN)."""
    from vispos.config import config_from_dict
    from vispos.geometry import Rig

    try:
        cfg = config_from_dict(doc, "config.yaml")
    except VisposError:
        return
    rig = Rig.from_config(cfg)
    for cam in rig.cameras:
        assert np.all(np.isfinite(cam.K)) and np.all(np.isfinite(cam.R_body_from_cam))
    assert all(np.all(np.isfinite(m.center_ned_m)) for m in rig.markers.values())


def test_regression_a_nan_in_a_config_is_refused_naming_its_key():
    import pytest

    from vispos.config import config_from_dict
    from vispos.errors import ConfigError

    doc = _config_doc()
    doc["stereo"]["R"][1][1] = float("nan")
    with pytest.raises(ConfigError, match=r"stereo\.R\.1\.1: Input should be a finite number"):
        config_from_dict(doc, "config.yaml")


@FUZZ
@given(st.text(max_size=400))
def test_config_yaml_text_of_any_kind_gives_a_config_or_our_error(tmp_path_factory, text):
    from vispos.config import load_config

    p = tmp_path_factory.mktemp("cfg") / "c.yaml"
    p.write_text(text)
    try:
        load_config(p)
    except VisposError:
        pass


def _garbled_lines(base: list[str]):
    line = st.one_of(st.sampled_from(base), st.text(max_size=60),
                     st.builds(lambda s, k: s[:k], st.sampled_from(base), st.integers(0, 40)),
                     st.builds(lambda s: s.replace("7200", "nan"), st.sampled_from(base)))
    return st.lists(line, max_size=12)


FRAMES = (SAMPLE / "frames.csv").read_text().splitlines()
TRUTH = (SAMPLE / "truth.csv").read_text().splitlines()


@FUZZ
@given(st.booleans(), _garbled_lines(FRAMES[1:6]))
def test_a_garbled_frames_csv_gives_frames_or_our_error(tmp_path_factory, keep_header, rows):
    from vispos.io.sources import RecordingSource

    d = tmp_path_factory.mktemp("rec")
    (d / "frames.csv").write_text("\n".join(([FRAMES[0]] if keep_header else []) + rows) + "\n")
    try:
        src = RecordingSource(d)
    except VisposError:
        return
    for frame in src:  # a bad row is an error frame, counted; images missing: error frames too
        assert frame is not None


@FUZZ
@given(_garbled_lines(["1.0,0.01,0.02,0.5,0.0,0.0,0.01", "1.05,0.01,0.02,0.5,0.0,0.0,0.01"]))
def test_a_garbled_attitude_csv_gives_finite_samples(tmp_path_factory, rows):
    from vispos.io.sources import ATTITUDE_COLUMNS, read_attitude

    p = tmp_path_factory.mktemp("att") / "attitude.csv"
    p.write_text("\n".join([",".join(ATTITUDE_COLUMNS)] + rows) + "\n")
    try:
        samples = read_attitude(p, [])
    except VisposError:
        return
    assert all(math.isfinite(a.t_s) and math.isfinite(a.yaw_rad) for a in samples)


@FUZZ
@given(_garbled_lines(TRUTH[1:6]))
def test_a_garbled_truth_csv_gives_rows_or_our_error(tmp_path_factory, rows):
    from vispos.io.sources import read_truth

    p = tmp_path_factory.mktemp("truth") / "truth.csv"
    p.write_text("\n".join([TRUTH[0]] + rows) + "\n")
    try:
        t = read_truth(p)
    except VisposError:
        return
    assert np.asarray(t).ndim == 2


def _fix_lines() -> list[str]:
    from vispos.io.logs import fix_to_dict
    from vispos.records import Fix

    f = Fix(1.0, 3, "stereo", np.array([5.0, 0.1, 0.2]), np.eye(3) * 1e-4, np.array([-5.0, 0.0, 0.0]),
            np.eye(3) * 1e-4, 0.01, 1e-4, 5.0, 0.2, frame_index=0)
    return [json.dumps(fix_to_dict(f)), '{"frame": {"t_s": 1.0, "index": 0, "fixes": 1}}']


@FUZZ
@given(st.lists(st.one_of(mutated(json.loads(_fix_lines()[0])).map(json.dumps),
                          st.sampled_from(_fix_lines()), st.text(max_size=40)), max_size=8),
       st.booleans())
def test_a_mutated_fixes_log_gives_records_or_our_error(tmp_path_factory, lines, skip_bad):
    from vispos.offline.replay import read_fix_log

    p = tmp_path_factory.mktemp("log") / "fixes.jsonl"
    p.write_text("\n".join(lines) + "\n")
    try:
        read_fix_log(p, skip_bad=skip_bad)
    except VisposError:
        pass


def _mavlink_stream() -> bytes:
    from pymavlink.dialects.v20 import common as mav2

    ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    return b"".join([
        ap.heartbeat_encode(mav2.MAV_TYPE_SURFACE_BOAT, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                            mav2.MAV_STATE_ACTIVE).pack(ap),
        ap.attitude_encode(1000, 0.01, 0.02, 0.5, 0.0, 0.0, 0.01).pack(ap),
        ap.timesync_encode(0, 123456789).pack(ap),
        ap.gps_global_origin_encode(634305000, 103951000, 0).pack(ap),
    ])


@FUZZ
@given(st.lists(st.one_of(st.just(_mavlink_stream()), st.binary(max_size=64),
                          st.builds(lambda b, k: b[:k] + bytes([b[k] ^ 0x5A]) + b[k + 1:],
                                    st.just(_mavlink_stream()), st.integers(0, 60))), max_size=6),
       st.lists(st.integers(1, 40), min_size=1, max_size=8), st.booleans())
def test_the_mavlink_input_stream_never_raises(chunks, cuts, signed):
    """Valid packets, garbage and bit-flipped packets, delivered in pieces split at random
    byte boundaries, signed bridge or not: the bridge reads them all without raising."""
    from vispos.bridges.mavlink import MavlinkBridge
    from vispos.bridges.transports import MemoryTransport

    data = b"".join(chunks)
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, 63.43, 10.39, 0.0, signing_key=bytes(range(32)) if signed else None,
                           wall_clock=lambda: 1.7e9)
    k, t = 0, 0.0
    while k < len(data):
        n = cuts[int(t * 10) % len(cuts)]
        transport.feed(data[k:k + n])
        bridge.tick(t)
        k += n
        t += 0.1
    bridge.tick(t)
    assert bridge.bad_packets >= 0


JPEG = (SAMPLE / "left" / "000000.jpg").read_bytes()


@FUZZ
@given(st.one_of(st.binary(max_size=200),
                 st.builds(lambda k: JPEG[:k], st.integers(0, len(JPEG))),
                 st.builds(lambda k, b: JPEG[:k] + bytes([JPEG[k] ^ b]) + JPEG[k + 1:],
                           st.integers(0, len(JPEG) - 1), st.integers(1, 255))))
def test_a_damaged_image_in_a_recording_is_an_error_frame(tmp_path_factory, image):
    """Truncated, bit-flipped or random image files: the recording yields the frame (an
    error frame, counted and skipped by the pipeline, or a decoded image), never raises."""
    from vispos.io.sources import RecordingSource

    d = tmp_path_factory.mktemp("img")
    (d / "left").mkdir()
    (d / "right").mkdir()
    (d / "left" / "000000.jpg").write_bytes(image)
    (d / "right" / "000000.jpg").write_bytes(JPEG)
    (d / "frames.csv").write_text(FRAMES[0] + "\n" + FRAMES[1] + "\n")
    frames = list(RecordingSource(d))
    assert len(frames) == 1


def test_regression_a_rig_json_rotation_with_a_null_row_is_our_error():
    """Found by the rig.json property (the traceback an outsider's mutation hit): a
    R_body_from_left_cam that numpy cannot make a float matrix of raised ValueError."""
    import pytest

    from vispos.errors import ConfigError
    from vispos.rig_json import config_from_rig_json

    rig = copy.deepcopy(RIG)
    rig["R_body_from_left_cam"][0] = None
    with pytest.raises(ConfigError, match="R_body_from_left_cam"):
        config_from_rig_json(rig, "rig.json")


def test_regression_an_infinite_marker_id_or_count_in_a_log_is_our_error(tmp_path):
    """Found by bench/fuzz.py (80 000 inputs): ``"marker_id": Infinity`` (and an infinite
    frame index, or a filtered log's reset_counter) raised OverflowError from int()."""
    import pytest

    from vispos.offline.evaluation import read_filtered_log
    from vispos.offline.replay import LogError, read_fix_log

    fix = json.loads(_fix_lines()[0])
    for line in (json.dumps({**fix, "marker_id": float("inf")}),
                 '{"frame": {"t_s": 1.0, "index": Infinity, "fixes": 1}}'):
        p = tmp_path / "fixes.jsonl"
        p.write_text(line + "\n")
        with pytest.raises(LogError):
            read_fix_log(p)
    est = {"t_s": 1.0, "p_ned_m": [0, 0, 0], "v_ned_mps": [0, 0, 0], "roll_rad": 0, "pitch_rad": 0,
           "yaw_rad": 0, "cov_ned_m2": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "yaw_var_rad2": 1,
           "status": "ok", "reset_counter": float("inf")}
    p = tmp_path / "filtered.jsonl"
    p.write_text(json.dumps(est) + "\n")
    try:
        read_filtered_log(p)
    except VisposError:
        pass


# ---------------------------------------------------------------- calibration image sets
#
# `vispos calibrate` reads a folder of chessboard stereo pairs (vispos/setup/calibrate.py).
# The base set: five of OpenCV's real pairs (data/opencv_stereo) at half size (320x240, left
# as PNG, right as JPEG), all five boards found, so one calibration takes ~0.1 s. The set is
# then damaged the way a copied SD card or a careless folder is: files truncated, bit-flipped,
# replaced by random bytes or text, resized (mismatched sizes, down to 1x1), re-encoded at
# another depth, deleted (a missing partner), swapped (a mismatched pair), extra files and
# folders with image names, a PNG header claiming huge dimensions. The in-suite run is kept
# to a few examples (calibration is slow); bench/fuzz.py runs it for longer.

CALIB_EXAMPLES = EXAMPLES if "VISPOS_FUZZ_EXAMPLES" in os.environ else 12
STEREO = ROOT / "data" / "opencv_stereo"


def _calibration_set() -> dict[str, bytes]:
    import cv2

    files = {}
    for i in (1, 3, 4, 5, 6):
        for side, ext in (("left", ".png"), ("right", ".jpg")):
            g = cv2.imread(str(STEREO / f"{side}{i:02d}.jpg"), cv2.IMREAD_GRAYSCALE)
            g = cv2.resize(g, (320, 240), interpolation=cv2.INTER_AREA)
            files[f"{side}/{side}{i:02d}{ext}"] = cv2.imencode(ext, g)[1].tobytes()
    return files


CAL_SET = _calibration_set()
CAL_NAMES = sorted(CAL_SET)


def _png_header(w: int, h: int) -> bytes:
    """A PNG signature and IHDR claiming w x h pixels, and no image data."""
    import struct
    import zlib

    ihdr = b"IHDR" + struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + ihdr + struct.pack(">I", zlib.crc32(ihdr))


def _reencoded(data: bytes, name: str, how: str, w: int, h: int) -> bytes:
    """``data`` decoded and written back resized to w x h, or at another depth."""
    import cv2

    g = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if g is None:
        return data
    ext = Path(name).suffix
    if how == "resize":
        g = cv2.resize(g, (w, h), interpolation=cv2.INTER_AREA)
    elif how == "16bit":
        g, ext = g.astype(np.uint16) * 257, ".png"
    elif how == "colour":
        g = cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    elif how == "alpha":
        g, ext = cv2.cvtColor(g, cv2.COLOR_GRAY2BGRA), ".png"
    return cv2.imencode(ext, g)[1].tobytes()


EXTRA_NAMES = ["left/left07.png", "right/right07.jpg", "left/left_03.png", "right/R03.jpg",
               "left/notes.txt", "right/left01.jpg", "left/Thumbs.db", "left/left.png",
               "right/right.png", "right/right99.tif", "left/left08.bmp"]


KINDS_OF_DAMAGE = ["truncate", "flip", "random", "resize", "16bit", "colour", "alpha", "delete",
                   "swap", "extra", "folder", "huge"]
# what an "extra" file holds: random bytes, text, or another pair's image (an index)
EXTRA_CONTENT = st.one_of(st.binary(max_size=200), st.just(b"not an image\n"),
                          st.integers(0, len(CAL_NAMES) - 1))
SIDE = st.one_of(st.integers(1, 40), st.integers(41, 400))


@st.composite
def damage(draw):
    """1-3 kinds of damage to the base calibration set, as (kind, file, parameters)
    tuples (short to print; :func:`_damaged` applies them)."""
    ops = []
    for _ in range(draw(st.integers(1, 3))):
        how = draw(st.sampled_from(KINDS_OF_DAMAGE))
        name = draw(st.sampled_from(CAL_NAMES))
        if how == "truncate":
            arg = draw(st.floats(0.0, 1.0, exclude_max=True))
        elif how == "flip":
            arg = (draw(st.floats(0.0, 1.0, exclude_max=True)), draw(st.integers(1, 255)))
        elif how == "random":
            arg = draw(st.binary(max_size=300))
        elif how in ("resize", "16bit", "colour", "alpha"):
            arg = (draw(SIDE), draw(SIDE))
        elif how == "swap":
            arg = draw(st.sampled_from(CAL_NAMES))
        elif how == "extra":
            name = draw(st.sampled_from(EXTRA_NAMES))
            arg = draw(EXTRA_CONTENT)
        elif how == "folder":
            name, arg = draw(st.sampled_from(EXTRA_NAMES)), None
        elif how == "huge":
            arg = (draw(st.sampled_from([1, 2**15, 2**16, 2**31 - 1])),
                   draw(st.sampled_from([1, 2**15, 2**16, 2**31 - 1])))
        else:
            arg = None
        ops.append((how, name, arg))
    return ops


def _damaged(ops) -> dict[str, bytes | None]:
    """The base calibration set with ``ops`` applied: name -> bytes (None: a folder)."""
    files: dict[str, bytes | None] = dict(CAL_SET)
    for how, name, arg in ops:
        data = files.get(name) or CAL_SET.get(name) or CAL_SET[CAL_NAMES[0]]
        if how == "truncate":
            files[name] = data[:int(arg * len(data))]
        elif how == "flip":
            k = int(arg[0] * len(data))
            files[name] = data[:k] + bytes([data[k] ^ arg[1]]) + data[k + 1:]
        elif how == "random":
            files[name] = arg
        elif how in ("resize", "16bit", "colour", "alpha"):
            files[name] = _reencoded(data, name, how, *arg)
        elif how == "delete":
            files.pop(name, None)
        elif how == "swap":
            files[name], files[arg] = files.get(arg) or CAL_SET[arg], data
        elif how == "extra":
            files[name] = CAL_SET[CAL_NAMES[arg]] if isinstance(arg, int) else arg
        elif how == "folder":
            files[name] = None
        else:
            files[name] = _png_header(*arg)
    return files


def _calibrate(files: dict[str, bytes | None], d: Path, board: str = "chessboard:9x6:0.025"):
    """``vispos calibrate`` on the set written under d: (exit status, stdout, stderr)."""
    import contextlib
    import io

    from vispos.cli import main

    for side in ("left", "right"):
        (d / side).mkdir(parents=True, exist_ok=True)
    for name, data in files.items():
        if data is None:
            (d / name).mkdir(exist_ok=True)
        else:
            (d / name).write_bytes(data)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["calibrate", "--left", str(d / "left"), "--right", str(d / "right"),
                   "--board", board, "--out", str(d / "out" / "cal.yaml"), "--quiet"])
    return rc, out.getvalue(), err.getvalue()


def _assert_calibrated_or_our_error(rc: int, out: str, err: str, d: Path) -> None:
    """Exit 0 with every pair used or rejected with its reason (the count printed), or
    exit 2 with one line ``vispos: error: ...``. Anything else raised fails the property."""
    if rc == 2:
        assert err.startswith("vispos: error: ") and err.count("\n") == 1, err
        return
    assert rc == 0, (rc, err)
    rep = json.loads((d / "out" / "cal_report.json").read_text())
    pairs = rep["pairs"]
    used = [p for p in pairs if p["rejected"] is None]
    assert all(isinstance(p["rejected"], str) and p["rejected"] for p in pairs if p not in used)
    assert len(used) >= 3
    assert f"{len(used)} of {len(pairs)} pairs used" in out
    assert np.all(np.isfinite(rep["left"]["K"])) and np.all(np.isfinite(rep["T_m"]))


@settings(FUZZ, max_examples=CALIB_EXAMPLES)
@given(damage())
def test_a_damaged_calibration_set_gives_a_calibration_or_our_error(tmp_path_factory, ops):
    d = tmp_path_factory.mktemp("cal")
    _assert_calibrated_or_our_error(*_calibrate(_damaged(ops), d), d)


COUNT = st.one_of(st.integers(0, 12), st.sampled_from([100, 101, 10**6, 10**12]))


@FUZZ
@given(st.one_of(
    st.text(max_size=40),
    st.builds(lambda c, r, s: f"chessboard:{c}x{r}:{s}", COUNT, COUNT,
              st.sampled_from(["0.025", "1", "0", "-1", "inf", "nan", "1e308", "1e-300", "x"])),
    st.builds(lambda c, r, s, m, dic: f"charuco:{c}x{r}:{s}:{m}:{dic}", COUNT, COUNT,
              st.sampled_from(["0.04", "inf", "1e308", "1e-300", "0", "10"]),
              st.sampled_from(["0.03", "1e-301", "0.05", "nan"]),
              st.sampled_from(["DICT_4X4_50", "DICT_6X6_250", "DICT_APRILTAG_36h11", "DICT_X",
                               "ArucoDetector"]))))
def test_a_board_spec_gives_a_board_that_searches_an_image_or_our_error(spec):
    """Any --board text: our error, or a board whose search on an image (tiny or not)
    returns found / not found; never an OpenCV exception."""
    from vispos.setup.calibrate import BoardDetector, CalibrationError, parse_board

    try:
        board = parse_board(spec)
    except CalibrationError:
        return
    det = BoardDetector(board)
    for shape in ((240, 320), (12, 12), (1, 1)):
        view, reason = det.detect(np.full(shape, 128, np.uint8))
        assert view is None and reason
    assert np.all(np.isfinite(board.object_points_m()))


def test_regression_board_specs_opencv_cannot_take_are_our_error():
    """Found by the board-spec property: a chessboard of 2 inner corners one way
    (findChessboardCorners raised cv2.error), sizes of inf / 1e308 (the board's points
    inf) and a ChArUco marker of 1e-100 m (CharucoBoard raised SystemError) passed
    parse_board and gave tracebacks."""
    import pytest

    from vispos.setup.calibrate import CalibrationError, parse_board

    for spec, words in (("chessboard:3x2:0.025", "at least 3x3 inner corners"),
                        ("chessboard:9x6:inf", "in metres"), ("chessboard:9x6:1e308", "in metres"),
                        ("charuco:3x3:1:1e-100:DICT_4X4_50", "in metres"),
                        ("chessboard:1000000x6:0.025", "at most 100 per side")):
        with pytest.raises(CalibrationError, match=words):
            parse_board(spec)
    assert parse_board("chessboard:4x3:0.025").n_corners == 12


def test_regression_a_tiny_image_in_a_calibration_set_is_a_rejected_pair(tmp_path):
    """Found by the calibration-set property: an image under ~15 px made OpenCV's chessboard
    search raise (adaptiveThreshold's block size) through `vispos calibrate`. Now the pair is
    rejected with the reason: with the other images larger that is our 'different sizes'
    error, with every image tiny it is 'no usable pairs', the reason given."""
    from vispos.setup.calibrate import BoardDetector, parse_board

    view, reason = BoardDetector(parse_board("chessboard:9x6:0.025")).detect(
        np.full((10, 12), 128, np.uint8))
    assert view is None and "board search failed on this 12x10 px image" in reason
    rc, _, err = _calibrate(_damaged([("resize", "left/left01.png", (10, 10))]), tmp_path / "a")
    assert rc == 2 and "images of different sizes" in err and err.count("\n") == 1
    tiny = [("resize", n, (12, 9)) for n in CAL_NAMES]
    rc, _, err = _calibrate(_damaged(tiny), tmp_path / "b")
    assert rc == 2 and "0 usable image pairs" in err and "board search failed" in err
    assert err.count("\n") == 1
