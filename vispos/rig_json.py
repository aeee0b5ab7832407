"""``rig.json`` <-> :class:`~vispos.config.Config`: the rig description of a recording.

A recording (``vispos simulate``, the daemon's frame recorder, ``data/vispos_sample_quay``)
carries its rig as ``rig.json`` (docs/formats.md): cameras, stereo extrinsics, the mount,
the ArUco dictionary, the marker map and the datum. In: a parsed ``rig.json`` mapping (and
optionally a config mapping for what the rig does not describe); out: a validated Config
(:func:`config_from_rig_json`, as :func:`vispos.config.load_config` does for a ``.json``
path). In: a Config; out: the ``rig.json`` mapping (:func:`rig_json_from_config`).

What a newcomer may touch here: how rig.json keys map to config keys, and the reading of
the mount's angles. The config's keys, defaults and ranges are not here: they live once,
in the models of :mod:`vispos.config`; a rig.json is validated by them.
"""

from __future__ import annotations

import warnings

import numpy as np

from vispos.config import CameraConfig, Config, config_from_dict
from vispos.errors import ConfigError


def rig_json_from_config(cfg: Config) -> dict:
    """The recording's ``rig.json`` description (sample-quay layout) of a Config."""
    def cam(c: CameraConfig) -> dict:
        return {"size": list(c.size_px), "K": c.K, "D": list(c.D)}

    out = {
        "camera_left": cam(cfg.cameras.left),
        "dictionary": cfg.aruco.dictionary,
        "markers_map": [m.model_dump() for m in cfg.markers],
        "left_cam_in_body_m": cfg.mount.left_cam_in_body_m,
        "R_body_from_left_cam": cfg.mount.R_body_from_left_cam,
        "datum": cfg.datum.model_dump(),
    }
    if cfg.cameras.right is not None and cfg.stereo is not None:
        out["camera_right"] = cam(cfg.cameras.right)
        out["stereo_R"] = cfg.stereo.R
        out["stereo_T"] = cfg.stereo.T_m
    return out


# a camera looking straight ahead, level: its axes (x right, y down, z forward) in body FRD
CAMERA_AXES_IN_BODY = ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))


def _rig_json_mount_rotation(rig: dict, source: str) -> list[list[float]]:
    """``R_body_from_left_cam`` of a rig.json, with its ``left_cam_rpy_in_body_deg`` (the
    mount's roll, pitch, yaw; Z-Y-X as in truth.csv: R = Rz Ry Rx CAMERA_AXES_IN_BODY) taken
    into account. The matrix alone is used when it already holds the angles (the two agree
    within 0.1 deg) or the angles are zero; a matrix that is the plain straight-ahead camera
    with non-zero angles beside it gets the angles applied (a writer that gives them as the
    "extra" mount rotation: a 20 degree mount left out puts every fix metres off); a matrix
    that is neither is used as it is, with a warning naming both keys."""

    try:
        R = np.asarray(rig["R_body_from_left_cam"], float)
    except (TypeError, ValueError):
        raise ConfigError(f"invalid rig description {source}: R_body_from_left_cam must be a 3x3 "
                          f"rotation matrix of numbers, got {rig['R_body_from_left_cam']!r}") from None
    rpy = rig.get("left_cam_rpy_in_body_deg")
    if rpy is None:
        return R.tolist()
    try:
        r, p, y = np.radians(np.asarray(rpy, float).reshape(3))
    except (TypeError, ValueError):
        raise ConfigError(f"invalid rig description {source}: left_cam_rpy_in_body_deg must be "
                          f"[roll, pitch, yaw] in degrees (3 numbers), got {rpy!r}") from None
    if not np.any([r, p, y]):
        return R.tolist()
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    R_angles = Rz @ Ry @ Rx @ np.asarray(CAMERA_AXES_IN_BODY)
    if R.shape == (3, 3) and np.abs(R - R_angles).max() < np.radians(0.1):
        return R.tolist()
    if R.shape == (3, 3) and np.abs(R - np.asarray(CAMERA_AXES_IN_BODY)).max() < 1e-6:
        return R_angles.tolist()
    warnings.warn(f"{source}: R_body_from_left_cam {R.round(4).tolist()} does not hold "
                  f"left_cam_rpy_in_body_deg {list(rpy)} (R = Rz(yaw) Ry(pitch) Rx(roll) x the "
                  "straight-ahead camera) and is not the straight-ahead camera: the matrix is used, "
                  "the angles are not", stacklevel=3)
    return R.tolist()


def config_from_rig_json(rig: dict, source: str = "rig.json", base: dict | None = None) -> Config:
    """Build a Config from a ``rig.json`` (the rig description of a recording, docs/formats.md).

    Settings the rig does not describe (filter, detection, outputs) come from
    ``base`` (a config mapping) or the defaults.
    """
    try:
        data: dict = dict(base or {})
        data["cameras"] = {"left": {"size_px": rig["camera_left"]["size"],
                                    "K": rig["camera_left"]["K"], "D": rig["camera_left"]["D"]}}
        if "camera_right" in rig:
            data["cameras"]["right"] = {"size_px": rig["camera_right"]["size"],
                                        "K": rig["camera_right"]["K"],
                                        "D": rig["camera_right"]["D"]}
            stereo = dict(data.get("stereo") or {})
            stereo.update({"R": rig["stereo_R"], "T_m": rig["stereo_T"]})
            data["stereo"] = stereo
        data["mount"] = {"left_cam_in_body_m": rig["left_cam_in_body_m"],
                         "R_body_from_left_cam": _rig_json_mount_rotation(rig, source)}
        aruco = dict(data.get("aruco") or {})
        aruco["dictionary"] = rig["dictionary"]
        data["aruco"] = aruco
        data["markers"] = [{k: m[k] for k in ("id", "size_m", "center_ned_m", "facing_deg")}
                           for m in rig["markers_map"]]
        data["datum"] = rig["datum"]
    except (KeyError, TypeError) as exc:
        raise ConfigError(f"invalid rig description {source}: missing or malformed key {exc}") from None
    return config_from_dict(data, source=source)
