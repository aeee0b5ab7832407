"""Faults injected into an existing recording (docs/formats.md), for a rehearsal of issue 3's
held-out evaluation on images the project did not render (bench/heldout_rehearsal.py).

The held-out scenes come from another renderer on an unseen rig: a camera yawed in the
body, decoys and a phantom copy of a mapped id, 60 ms skew on some pairs, dropped frames,
an ``attitude.csv`` with realistic AHRS errors. Those that need no renderer are applied
here to a recording with ground truth (the independent sample, data/vispos_sample_quay):

* :func:`drop_frames`: rows taken out of ``frames.csv`` (index gaps, as a dropped trigger).
* :func:`skew_right`: some pairs' right image from another instant, with its own stamp (the
  previous trigger's image; the pair in between taken out so no image counts twice): the
  stereo pairing must refuse the pair (mono fixes only, each at its own time). The sample is
  at 2 fps, so the skew is 0.5 s, not the held-out scenes' 60 ms.
* :func:`restamp_right`: some right images stamped later than they were taken (a timestamp
  error, beyond the held-out kinds: it shows what a wrong capture stamp does).
* :func:`paste_marker`: a flat ArUco square drawn into both images where a marker of the
  given id, size and pose on the quay would appear (its corners projected through the
  rig and the true pose, the square warped by their homography, with a white quiet zone,
  blurred as the optics blur and with the image's own noise):
  a phantom copy of a mapped id, an unmapped id, a mapped id of the wrong size.
* :func:`yaw_mount`: the camera turned ``yaw_deg`` in the body. The camera's pose in the dock
  stays what the images show; the body frame turns the other way under it, so the config's
  mount and ``truth.csv`` are rewritten to match (the vessel now crabs relative to its
  cameras' view).
* :func:`write_attitude`: an ``attitude.csv`` from the truth at ``rate_hz`` (interpolated,
  body rates from the Euler-angle differences) with AHRS errors: white and slowly varying
  (Gauss-Markov) roll/pitch noise, gyro biases and noise, a compass offset.

Images a function changes are written as PNG beside the originals (no second JPEG pass);
``frames.csv`` then points at them. All randomness is seeded.
"""

from __future__ import annotations

import csv
import math
import shutil
from pathlib import Path

import cv2
import numpy as np

from vispos.config import Config
from vispos.fixes.solver import euler_rate_matrix
from vispos.geometry import (
    Rig,
    marker_corners_local,
    ned_from_body_rpy,
    ned_from_marker,
    project_cam,
    rot_z,
    rpy_from_ned_from_body,
    wrap_angle,
)
from vispos.io.sources import ATTITUDE_COLUMNS, FRAMES_COLUMNS, TRUTH_COLUMNS, read_truth
from vispos.offline.metrics import Truth
from vispos.simulator.recording import write_csv_table

MIN_DEPTH_M = 0.3  # a pasted marker with a corner nearer the camera than this is not drawn
PASTE_BLUR_PX = 0.8  # Gaussian blur (px) of a pasted marker, about the sample's optics


def copy_recording(src: str | Path, dst: str | Path) -> Path:
    """A copy of the recording ``src`` at ``dst`` (frames.csv, truth.csv, attitude.csv, rig.json
    and the images frames.csv names)."""
    src, dst = Path(src), Path(dst)
    dst.mkdir(parents=True, exist_ok=True)
    for name in ("frames.csv", "truth.csv", "attitude.csv", "rig.json"):
        if (src / name).exists():
            shutil.copy2(src / name, dst / name)
    for row in read_frames(dst):
        for side in ("left", "right"):
            if row[side]:
                (dst / row[side]).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src / row[side], dst / row[side])
    return dst


def read_frames(rec: Path) -> list[dict]:
    with (Path(rec) / "frames.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def write_frames(rec: Path, rows: list[dict]) -> None:
    with (Path(rec) / "frames.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, FRAMES_COLUMNS, lineterminator="\n")
        w.writeheader()
        w.writerows(rows)


def drop_frames(rec: Path, indices) -> int:
    """Take the rows whose ``index`` is in ``indices`` out of frames.csv; returns how many."""
    drop = {int(i) for i in indices}
    rows = read_frames(rec)
    kept = [r for r in rows if int(r["index"]) not in drop]
    write_frames(rec, kept)
    return len(rows) - len(kept)


def restamp_right(rec: Path, every: int, skew_s: float, first: int = 1) -> list[int]:
    """Stamp the right image of every ``every``-th pair (from row ``first``) ``skew_s`` later,
    the image unchanged (a timestamp error, not a skew); returns the frame indices changed."""
    rows = read_frames(rec)
    changed = []
    for k, r in enumerate(rows):
        if k >= first and (k - first) % every == 0 and r["right"]:
            r["t_right_s"] = f"{float(r['t_right_s']) + skew_s:.6f}"
            changed.append(int(r["index"]))
    write_frames(rec, rows)
    return changed


def skew_right(rec: Path, indices, honest_stamp: bool = True) -> int:
    """The right image of each pair in ``indices`` (frame indices) replaced by the previous
    pair's right image with its own stamp (``honest_stamp``; else stamped as the pair's left),
    that previous pair taken out (so no image is seen twice): a right camera that missed a
    trigger and delivered its last frame. Returns the number of pairs skewed."""
    want = {int(i) for i in indices}
    rows = read_frames(rec)
    out, n = [], 0
    for k, r in enumerate(rows):
        if int(r["index"]) in want and k > 0 and rows[k - 1]["right"]:
            prev = out.pop()  # the previous pair goes; its right image stays, in this pair
            r = {**r, "right": prev["right"],
                 "t_right_s": prev["t_right_s"] if honest_stamp else r["t_right_s"]}
            n += 1
        out.append(r)
    write_frames(rec, out)
    return n


def marker_patch(dictionary: str, marker_id: int, module_px: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """(image, 4 x 2 pixel corners TL TR BR BL of its black square): the marker with a white
    quiet zone of one module."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    cells = d.markerSize + 2
    side = cells * module_px
    img = np.full((side + 2 * module_px, side + 2 * module_px), 255, np.uint8)
    img[module_px:module_px + side, module_px:module_px + side] = \
        cv2.aruco.generateImageMarker(d, marker_id, side)
    a, b = float(module_px), float(module_px + side)
    return img, np.array([[a, a], [b, a], [b, b], [a, b]], np.float32)


def paste_marker(rec: Path, cfg: Config, marker_id: int, size_m: float, center_ned_m, facing_deg: float,
                 dictionary: str | None = None, black: float = 30.0, white: float = 205.0,
                 blur_px: float = PASTE_BLUR_PX, seed: int = 0) -> int:
    """Draw a square marker (``marker_id`` of ``dictionary``, default the config's; black square
    ``size_m``; centre and facing on the quay as in the config's ``markers``) into every image
    of the recording where it is in front of the camera, as the true pose shows it: blurred
    by ``blur_px`` (Gaussian sigma, px) and with noise of the image's own level (a robust
    estimate from its high-pass), seeded by ``seed`` and the id. Returns the number of
    images drawn into."""
    rec = Path(rec)
    rig = Rig.from_config(cfg)
    truth = Truth(read_truth(Path(rec) / "truth.csv"))
    patch, src = marker_patch(dictionary or cfg.aruco.dictionary, marker_id)
    local = marker_corners_local(size_m) @ ned_from_marker(facing_deg).T + np.asarray(center_ned_m, float)
    # the quiet zone and the black square map through one homography per image
    level = (black + (white - black) * patch.astype(np.float32) / 255.0)
    rows = read_frames(rec)
    rng = np.random.default_rng([seed, marker_id])
    drawn = 0
    for r in rows:
        for side, cam in (("left", rig.left), ("right", rig.right)):
            if not r[side] or cam is None:
                continue
            pose = truth.at(float(r["t_left_s"]))  # the images are of the left stamp's instant
            if pose is None:
                continue
            p, rpy = pose
            body = (local - p) @ ned_from_body_rpy(*rpy)
            pc = cam.cam_from_body(body)
            if pc[:, 2].min() < MIN_DEPTH_M:
                continue
            dst = project_cam(pc, cam.K, cam.D).astype(np.float32)
            H = cv2.getPerspectiveTransform(src, dst)
            path = rec / r[side]
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            h, w = img.shape[:2]
            # the patch's footprint in the image, with room for the blur: work there only
            ph, pw = level.shape
            outline = cv2.perspectiveTransform(
                np.array([[[0, 0], [pw, 0], [pw, ph], [0, ph]]], np.float32), H)[0]
            pad = int(math.ceil(4.0 * blur_px)) + 2
            x0, y0 = (int(max(math.floor(v) - pad, 0)) for v in outline.min(axis=0))
            x1, y1 = int(min(math.ceil(outline[:, 0].max()) + pad, w)), int(min(math.ceil(outline[:, 1].max()) + pad, h))
            if x1 <= x0 or y1 <= y0:
                continue
            Hr = np.array([[1.0, 0.0, -x0], [0.0, 1.0, -y0], [0.0, 0.0, 1.0]]) @ H
            size = (x1 - x0, y1 - y0)
            warped = cv2.warpPerspective(level, Hr, size, flags=cv2.INTER_LINEAR)
            mask = cv2.warpPerspective(np.ones_like(level), Hr, size, flags=cv2.INTER_LINEAR)
            if mask.max() <= 0.0:
                continue
            if blur_px > 0.0:  # the optics' blur, as the rendered markers have it
                warped = cv2.GaussianBlur(warped, (0, 0), blur_px)
                mask = cv2.GaussianBlur(mask, (0, 0), blur_px)
                warped = np.where(mask > 1e-3, warped / np.maximum(mask, 1e-3), 0.0).astype(np.float32)
            # and the image's own noise, estimated around the spot (a noiseless square's edge
            # scatter would vouch for corners far better than the image allows)
            roi = img[y0:y1, x0:x1]
            gray = (roi if roi.ndim == 2 else cv2.cvtColor(roi, cv2.COLOR_BGR2GRAY)).astype(np.float32)
            hp = gray - cv2.GaussianBlur(gray, (0, 0), 2.0)
            noise = 1.4826 * float(np.median(np.abs(hp - np.median(hp))))
            warped = warped + noise * rng.standard_normal(warped.shape).astype(np.float32)
            if img.ndim == 3:
                warped, mask = warped[..., None], mask[..., None]
            out = img.astype(np.float32)
            out[y0:y1, x0:x1] = roi.astype(np.float32) * (1.0 - mask) + warped * mask
            new = path.with_suffix(".png")
            cv2.imwrite(str(new), np.clip(out + 0.5, 0, 255).astype(np.uint8))
            r[side] = str(new.relative_to(rec))
            drawn += 1
    write_frames(rec, rows)
    return drawn


def yaw_mount(rec: Path, cfg_data: dict, yaw_deg: float) -> dict:
    """The camera turned ``yaw_deg`` (clockwise seen from above) in the body: returns the config
    data with the mount turned (``R_body_from_left_cam`` and ``left_cam_in_body_m`` rotated about
    the body's down axis) and rewrites truth.csv for the body under it (same origin, attitude
    R_ned<-body Rz(-yaw)), so the images, the rig and the truth agree again."""
    Rz = rot_z(math.radians(yaw_deg))
    data = {**cfg_data, "mount": dict(cfg_data["mount"])}
    R_bc = np.asarray(data["mount"]["R_body_from_left_cam"], float)
    t_bc = np.asarray(data["mount"]["left_cam_in_body_m"], float)
    data["mount"]["R_body_from_left_cam"] = (Rz @ R_bc).tolist()
    data["mount"]["left_cam_in_body_m"] = (Rz @ t_bc).tolist()
    rows = read_truth(Path(rec) / "truth.csv")
    for r in rows:
        r[4:7] = rpy_from_ned_from_body(ned_from_body_rpy(*r[4:7]) @ Rz.T)
    rows[:, 6] = wrap_angle(rows[:, 6])
    write_csv_table(Path(rec) / "truth.csv", TRUTH_COLUMNS, rows)
    return data


def write_attitude(rec: Path, seed: int, rate_hz: float = 20.0, tilt_noise_deg: float = 0.2,
                   tilt_slow_deg: float = 0.3, tilt_time_s: float = 5.0,
                   gyro_bias_degps=(0.05, -0.05, 0.1), rate_noise_degps: float = 0.1,
                   compass_offset_deg: float = 5.0, compass_noise_deg: float = 1.0) -> int:
    """Write ``attitude.csv`` (docs/formats.md) from truth.csv at ``rate_hz`` with AHRS errors: roll
    and pitch off by white noise (``tilt_noise_deg``) plus a Gauss-Markov error
    (``tilt_slow_deg``, correlation ``tilt_time_s``), body rates from the truth's Euler-angle
    differences plus biases and white noise, the yaw a compass ``compass_offset_deg`` off.
    Returns the number of samples."""
    rows = read_truth(Path(rec) / "truth.csv")
    truth = Truth(rows)
    rng = np.random.default_rng(seed)
    d2r = math.pi / 180.0
    dt = 1.0 / rate_hz
    t = np.arange(rows[0, 0], rows[-1, 0] + 1e-9, dt)
    rpy = np.array([truth.at(ti)[1] for ti in t])
    rpy_dot = np.gradient(rpy, t, axis=0)
    slow = np.zeros(2)
    a = math.exp(-dt / tilt_time_s)
    out = []
    for k, ti in enumerate(t):
        slow = (a * slow + math.sqrt(1.0 - a * a) * tilt_slow_deg * d2r * rng.standard_normal(2)
                if k else tilt_slow_deg * d2r * rng.standard_normal(2))
        roll, pitch, yaw = rpy[k]
        pqr = np.linalg.solve(euler_rate_matrix(roll, pitch), rpy_dot[k])
        pqr = pqr + np.asarray(gyro_bias_degps) * d2r + rate_noise_degps * d2r * rng.standard_normal(3)
        tilt = np.array([roll, pitch]) + slow + tilt_noise_deg * d2r * rng.standard_normal(2)
        yaw_m = float(wrap_angle(yaw + (compass_offset_deg + compass_noise_deg * rng.standard_normal()) * d2r))
        out.append([ti, tilt[0], tilt[1], yaw_m, *pqr])
    write_csv_table(Path(rec) / "attitude.csv", ATTITUDE_COLUMNS, np.array(out))
    return len(out)


# -- the rehearsal's variants of a recording ------------------------------------------------

# (marker id, black square m, centre in the dock frame m, facing deg, what it stands for),
# placed on the sample's quay wall (north = 0, facing south) beside its markers 3, 4, 5
SAMPLE_DECOYS = (
    (4, 0.2628, (0.0, 2.0, -0.85), 180.0, "a phantom copy of mapped id 4, 2.4 m from it"),
    (9, 0.2628, (0.0, -2.2, -0.8), 180.0, "an unmapped id"),
    (3, 0.40, (0.0, 3.0, -0.9), 180.0, "mapped id 3 at the wrong size (0.40 m), 4.2 m from it"),
)
SAMPLE_DROPPED = (6, 13, 17)  # frame indices taken out (at 2 fps: 1 s gaps)
SAMPLE_DROPPED2 = (6, 7, 13, 14, 17, 18)  # variant dropped2: two at a time (1.5 s gaps)
SAMPLE_SKEWED = (3, 10, 21)  # pairs whose right image is the previous trigger's
STAMP_ERROR_S = 0.060  # variant stamp60: every 3rd right image stamped this late
STAMP_EVERY = 3
MOUNT_YAW_DEG = 20.0
# "all" joins the faults the held-out scenes have (not skewlie, stamp60: their stamps are right)
VARIANTS = ("clean", "dropped", "dropped2", "skew", "skewlie", "decoys", "yawed", "stamp60", "all")
HELD_OUT_KINDS = ("dropped", "skew", "decoys", "yawed")


def build_variant(name: str, src: str | Path, dst: str | Path, cfg_data: dict, seed: int = 7
                  ) -> tuple[Path, dict]:
    """The recording ``src`` (with truth.csv) with the faults of variant ``name`` (one of
    ``VARIANTS``, ``all`` for every one, or several joined by ``+``) at ``dst``, and the config
    data that describes its rig. The recording always gets an attitude.csv
    (:func:`write_attitude`, seeded), used only when the run is aided."""
    faults: set[str] = set()
    for part in name.split("+"):
        faults |= set(HELD_OUT_KINDS) if part == "all" else {part}
    unknown = faults - set(VARIANTS)
    if unknown:
        raise ValueError(f"unknown variant {', '.join(sorted(unknown))!r} (have: {', '.join(VARIANTS)}, "
                         "or several joined by '+')")
    rec = copy_recording(src, dst)
    if "decoys" in faults:
        cfg = Config.model_validate(cfg_data)
        for mid, size, centre, facing, _ in SAMPLE_DECOYS:
            paste_marker(rec, cfg, mid, size, centre, facing)
    if "yawed" in faults:
        cfg_data = yaw_mount(rec, cfg_data, MOUNT_YAW_DEG)
    if "skew" in faults:
        skew_right(rec, SAMPLE_SKEWED)
    if "skewlie" in faults:
        skew_right(rec, SAMPLE_SKEWED, honest_stamp=False)
    if "dropped" in faults:
        drop_frames(rec, SAMPLE_DROPPED)
    if "dropped2" in faults:
        drop_frames(rec, SAMPLE_DROPPED2)
    if "stamp60" in faults:
        restamp_right(rec, STAMP_EVERY, STAMP_ERROR_S)
    write_attitude(rec, seed)
    return rec, cfg_data


# issue 3's held-out medians (cm, < 4 / 4-7 / 7-12 m): aided, and 1.25 x the slice's unaided
TARGETS_CM = {"aided": (2.0, 4.0, 15.0), "unaided": (3.75, 10.0, 31.25)}


def rehearse(variant: str, aided: bool, work: Path, sample: Path) -> dict:
    """Build ``variant`` of the recording ``sample`` (the independent sample, its config the
    built-in ``sample_quay``) under ``work``, run it through the CLI (``vispos run``, as the
    held-out evaluation would), return the ``vispos metrics`` dict of its logs plus
    ``frames`` (processed), ``check_rejections`` (fixes kept out by a pre-filter check, by
    check name) and ``resets`` (the last reset_counter)."""
    import io
    from contextlib import redirect_stdout

    import yaml

    from vispos.cli import main
    from vispos.cli.metrics import metrics_of
    from vispos.config import builtin_config_path, load_config
    from vispos.geometry import Rig
    from vispos.offline.evaluation import read_filtered_log, read_truth_track
    from vispos.offline.replay import read_fix_log

    base = yaml.safe_load(Path(builtin_config_path("sample_quay")).read_text())
    rec, data = build_variant(variant, sample, work / f"{variant}_rec", base)
    cfg_path = work / f"{variant}.yaml"
    cfg_path.write_text(yaml.safe_dump(data, sort_keys=False))
    if not aided:
        (rec / "attitude.csv").unlink()
    out = work / f"{variant}_{'aided' if aided else 'unaided'}"
    with redirect_stdout(io.StringIO()):
        rc = main(["run", "--recording", str(rec), "--config", str(cfg_path), "--out", str(out),
                   "--no-mavlink", "--no-nmea", "--quiet"])
    if rc != 0:
        raise RuntimeError(f"vispos run failed on {variant} (exit {rc})")
    cfg = load_config(cfg_path)
    truth = read_truth_track(str(rec / "truth.csv"), cfg.datum)
    filt = read_filtered_log(str(out / "filtered.jsonl"))
    fixlog = read_fix_log(str(out / "fixes.jsonl"))
    m = metrics_of(Rig.from_config(cfg), truth, filt, fixlog)
    m["frames"] = len(fixlog.frames)
    checks: dict[str, int] = {}
    for g in filt.gates:
        if not g.accepted and (name := g.check_name) is not None:
            checks[name] = checks.get(name, 0) + 1
    m["check_rejections"] = checks
    m["resets"] = max((e.reset_counter for e in filt.estimates), default=0)
    return m
