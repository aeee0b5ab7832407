"""NavEstimate -> NMEA 0183 sentences, for autopilots and chart plotters that take a GPS.

Pure functions (:func:`nmea_sentences`) turn one estimate into GGA, RMC, VTG,
HDT, GST and (optionally) ZDA; :class:`NmeaBridge` is the thin shell that rate
limits and writes them to a transport.

Conventions:

* Position: the estimate's dock-NED position is converted to WGS84 through the
  datum with pymap3d's ``ned2geodetic`` (ellipsoidal, not flat earth). The
  datum altitude is taken as the height above mean sea level; GGA carries
  ``datum.alt_m - down`` as its altitude and leaves the geoid separation empty
  (we do not know it). Latitude/longitude are written with 7 decimals of
  minutes (1e-7 arc minute, about 0.2 mm).
* Time: ``NavEstimate.t_s`` is on the capture clock. UTC is
  ``t_s + utc_offset_s``; the default offset 0 treats the capture clock as UNIX
  time (true for a live camera stamped with the system clock; a replayed or
  simulated recording starting at 0 s reads as 1970-01-01).
* HDOP is the horizontal RMS position error in metres (sqrt(var_n + var_e)),
  i.e. a DOP for a user-equivalent range error of 1 m. GST carries the 1-sigma
  error ellipse and per-axis standard deviations in metres.
* The satellites field is ``00``: no satellites are used, and we do not pretend.
* Status (u-blox's convention): ``ok`` -> GGA quality 1, RMC status A, mode A;
  ``coasting`` (the filter dead-reckons), and an ``ok`` estimate no fix was fused into
  (``NavEstimate.fused`` False, the filter's prediction) -> quality 6, status A, mode E;
  ``init`` and ``lost`` -> per ``lost_policy``: ``silent`` sends nothing,
  ``invalid`` sends GGA/RMC/VTG with the time but empty position, quality 0,
  status V, mode N (and ZDA when enabled). A position is never marked valid
  unless it is the current estimate's.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Literal

import numpy as np
import pymap3d

from vispos.records import NavEstimate

from .transports import Transport

SENTENCE_TYPES = ("GGA", "RMC", "VTG", "HDT", "GST", "ZDA")
DEFAULT_SENTENCES = ("GGA", "RMC", "VTG", "HDT", "GST")
LOST_POLICIES = ("silent", "invalid")
KNOTS_PER_MPS = 3600.0 / 1852.0
KMH_PER_MPS = 3.6
_MIN_E7_PER_DEG = 60 * 10**7  # latitude/longitude unit: 1e-7 arc minute
_EPOCH = datetime(1970, 1, 1, tzinfo=UTC)


@dataclass(frozen=True, slots=True)
class Datum:
    """The dock frame's origin: WGS84 degrees, metres above mean sea level."""

    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"datum latitude {self.lat_deg} outside -90 <= lat <= 90 deg")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"datum longitude {self.lon_deg} outside -180 <= lon <= 180 deg")
        if not math.isfinite(self.alt_m):
            raise ValueError(f"datum altitude {self.alt_m} must be finite (m)")


@dataclass(frozen=True, slots=True)
class NmeaSettings:
    """What to send and how; see the module docstring for the conventions.

    ``talker``: two upper-case letters or digits (``GP``, ``GN``, ``II``);
    ``sentences``: a subset of :data:`SENTENCE_TYPES`, sent in that order;
    ``lost_policy``: ``silent`` or ``invalid``; ``utc_offset_s``: UTC minus
    capture clock, seconds.
    """

    talker: str = "GP"
    sentences: tuple[str, ...] = DEFAULT_SENTENCES
    lost_policy: Literal["silent", "invalid"] = "silent"
    utc_offset_s: float = 0.0

    def __post_init__(self) -> None:
        if len(self.talker) != 2 or not all(c.isupper() or c.isdigit() for c in self.talker):
            raise ValueError(f"NMEA talker {self.talker!r} must be 2 upper-case letters/digits")
        bad = [s for s in self.sentences if s not in SENTENCE_TYPES]
        if bad or not self.sentences:
            raise ValueError(f"NMEA sentences {list(self.sentences)}: choose from {SENTENCE_TYPES}")
        if self.lost_policy not in LOST_POLICIES:
            raise ValueError(f"NMEA lost_policy {self.lost_policy!r}: one of {LOST_POLICIES}")
        if not math.isfinite(self.utc_offset_s):
            raise ValueError(f"utc_offset_s {self.utc_offset_s} must be finite (s)")


# -- framing -------------------------------------------------------------------


def checksum(body: str) -> str:
    """XOR of the characters between ``$`` and ``*``, as two upper-case hex digits."""
    value = 0
    for byte in body.encode("ascii"):
        value ^= byte
    return f"{value:02X}"


def frame_sentence(body: str) -> str:
    """``body`` (e.g. ``GPGGA,...``) -> ``$body*CS\\r\\n``."""
    if any(c in body for c in "$*\r\n!") or not body.isascii():
        raise ValueError(f"NMEA body {body!r} contains a reserved or non-ASCII character")
    return f"${body}*{checksum(body)}\r\n"


# -- field formatting -------------------------------------------------------------


def _format_dm(value_deg: float, deg_digits: int, hemispheres: str) -> tuple[str, str]:
    """|degrees| -> (``D..DMM.mmmmmmm``, hemisphere letter) with 1e-7 minute resolution."""
    deg, minutes_e7 = divmod(round(abs(value_deg) * _MIN_E7_PER_DEG), _MIN_E7_PER_DEG)
    text = f"{deg:0{deg_digits}d}{minutes_e7 // 10**7:02d}.{minutes_e7 % 10**7:07d}"
    return text, hemispheres[0] if value_deg >= 0 else hemispheres[1]


def format_lat(lat_deg: float) -> tuple[str, str]:
    """Latitude degrees -> (``DDMM.mmmmmmm``, ``N``/``S``)."""
    if not -90.0 <= lat_deg <= 90.0:
        raise ValueError(f"latitude {lat_deg} outside -90 <= lat <= 90 deg")
    return _format_dm(lat_deg, 2, "NS")


def format_lon(lon_deg: float) -> tuple[str, str]:
    """Longitude degrees -> (``DDDMM.mmmmmmm``, ``E``/``W``)."""
    if not -180.0 <= lon_deg <= 180.0:
        raise ValueError(f"longitude {lon_deg} outside -180 <= lon <= 180 deg")
    return _format_dm(lon_deg, 3, "EW")


def utc_from_capture(t_s: float, utc_offset_s: float = 0.0) -> datetime:
    """Capture-clock seconds -> UTC datetime, rounded to the centisecond NMEA carries."""
    centis = round((t_s + utc_offset_s) * 100.0)
    return _EPOCH + timedelta(milliseconds=10 * centis)


def _hhmmss(t: datetime) -> str:
    return f"{t:%H%M%S}.{t.microsecond // 10000:02d}"


def _angle_deg(rad: float) -> float:
    """Radians -> degrees in [0, 360), as printed with 2 decimals (360.00 -> 0.00)."""
    deg = round(math.degrees(rad) % 360.0, 2)
    return 0.0 if deg >= 360.0 else deg


# -- geodesy and errors -------------------------------------------------------------


def geodetic_from_ned(p_ned_m: Sequence[float], datum: Datum) -> tuple[float, float, float]:
    """Dock NED metres -> (latitude deg, longitude deg, altitude m above MSL), WGS84."""
    n, e, d = (float(v) for v in p_ned_m)
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, datum.lat_deg, datum.lon_deg, datum.alt_m)
    lon = (float(lon) + 180.0) % 360.0 - 180.0
    return float(lat), lon, float(alt)


@dataclass(frozen=True, slots=True)
class HorizontalError:
    """1-sigma errors from a NED position covariance, metres and degrees."""

    sigma_north_m: float
    sigma_east_m: float
    sigma_down_m: float
    semi_major_m: float
    semi_minor_m: float
    orientation_deg: float  # semi-major axis, clockwise from true north, [0, 180)
    hdop: float  # sqrt(var_n + var_e), metres (DOP for a 1 m UERE)


def horizontal_error(cov_ned_m2: np.ndarray) -> HorizontalError:
    """The numbers GGA's HDOP and GST carry, from a 3x3 NED covariance (m^2)."""
    cov = np.asarray(cov_ned_m2, dtype=float)
    if cov.shape != (3, 3):
        raise ValueError(f"position covariance must be 3x3, got shape {cov.shape}")
    h = 0.5 * (cov[:2, :2] + cov[:2, :2].T)
    values, vectors = np.linalg.eigh(h)  # ascending
    major = vectors[:, 1]  # (north, east) components
    orientation = math.degrees(math.atan2(major[1], major[0])) % 180.0
    return HorizontalError(
        sigma_north_m=math.sqrt(max(cov[0, 0], 0.0)),
        sigma_east_m=math.sqrt(max(cov[1, 1], 0.0)),
        sigma_down_m=math.sqrt(max(cov[2, 2], 0.0)),
        semi_major_m=math.sqrt(max(values[1], 0.0)),
        semi_minor_m=math.sqrt(max(values[0], 0.0)),
        orientation_deg=0.0 if orientation >= 179.995 else orientation,
        hdop=math.sqrt(max(h[0, 0] + h[1, 1], 0.0)),
    )


def is_valid(est: NavEstimate) -> bool:
    """Whether ``est`` may be sent as a valid (or dead-reckoned) position."""
    return est.status in ("ok", "coasting") and _finite(est)


def _finite(est: NavEstimate) -> bool:
    values = np.concatenate([
        np.asarray(est.p_ned_m, dtype=float).ravel(),
        np.asarray(est.v_ned_mps, dtype=float).ravel(),
        np.asarray(est.cov_ned_m2, dtype=float).ravel(),
        [est.yaw_rad, est.t_s],
    ])
    return bool(np.all(np.isfinite(values)))


# -- sentences --------------------------------------------------------------------------


def nmea_sentences(est: NavEstimate, datum: Datum, settings: NmeaSettings = NmeaSettings()
                   ) -> list[str]:
    """The framed sentences (``$...*CS\\r\\n``) for one estimate; may be empty.

    ``ok`` and ``coasting`` estimates with finite values give every sentence in
    ``settings.sentences``; anything else (``init``, ``lost``, non-finite
    values, a time before 1970) gives nothing or the invalid set, per
    ``settings.lost_policy``.
    """
    valid = is_valid(est)
    if not math.isfinite(est.t_s) or not math.isfinite(est.t_s + settings.utc_offset_s) or (
        est.t_s + settings.utc_offset_s < 0.0
    ):
        return []  # no time to stamp an invalid sentence with either
    if not valid and settings.lost_policy == "silent":
        return []
    utc = utc_from_capture(est.t_s, settings.utc_offset_s)
    tk = settings.talker
    hms = _hhmmss(utc)
    date = f"{utc:%d%m%y}"
    out: list[str] = []
    if not valid:
        for kind in settings.sentences:
            if kind == "GGA":
                out.append(f"{tk}GGA,{hms},,,,,0,00,,,M,,M,,")
            elif kind == "RMC":
                out.append(f"{tk}RMC,{hms},V,,,,,,,{date},,,N")
            elif kind == "VTG":
                out.append(f"{tk}VTG,,T,,M,,N,,K,N")
            elif kind == "ZDA":
                out.append(f"{tk}ZDA,{hms},{utc:%d,%m,%Y},00,00")
        return [frame_sentence(b) for b in out]

    lat, lon, alt = geodetic_from_ned(est.p_ned_m, datum)
    lat_s, ns = format_lat(lat)
    lon_s, ew = format_lon(lon)
    # the filter's prediction (no fix fused at this time: NavEstimate.fused False) is dead
    # reckoning too, said as a receiver says its own: never a measured fix
    coasting = est.status == "coasting" or not est.fused
    quality, mode = (6, "E") if coasting else (1, "A")
    err = horizontal_error(est.cov_ned_m2)
    vn, ve = float(est.v_ned_mps[0]), float(est.v_ned_mps[1])
    speed_mps = math.hypot(vn, ve)
    course = _angle_deg(math.atan2(ve, vn))
    knots = f"{speed_mps * KNOTS_PER_MPS:.3f}"
    for kind in settings.sentences:
        if kind == "GGA":
            out.append(f"{tk}GGA,{hms},{lat_s},{ns},{lon_s},{ew},{quality},00,"
                       f"{err.hdop:.2f},{alt:.3f},M,,M,,")
        elif kind == "RMC":
            out.append(f"{tk}RMC,{hms},A,{lat_s},{ns},{lon_s},{ew},{knots},{course:.2f},"
                       f"{date},,,{mode}")
        elif kind == "VTG":
            out.append(f"{tk}VTG,{course:.2f},T,,M,{knots},N,"
                       f"{speed_mps * KMH_PER_MPS:.3f},K,{mode}")
        elif kind == "HDT":
            out.append(f"{tk}HDT,{_angle_deg(est.yaw_rad):.2f},T")
        elif kind == "GST":
            out.append(f"{tk}GST,{hms},,{err.semi_major_m:.3f},{err.semi_minor_m:.3f},"
                       f"{err.orientation_deg:.2f},{err.sigma_north_m:.3f},"
                       f"{err.sigma_east_m:.3f},{err.sigma_down_m:.3f}")
        elif kind == "ZDA":
            out.append(f"{tk}ZDA,{hms},{utc:%d,%m,%Y},00,00")
    return [frame_sentence(b) for b in out]


# -- the shell ---------------------------------------------------------------------------


class NmeaBridge:
    """Writes :func:`nmea_sentences` for each estimate to a transport, one sentence per write.

    ``rate_hz``: at most this many sentence sets per second of capture time
    (None: one per estimate). An estimate skipped by the rate limit is dropped,
    never sent later. Counters: ``sent`` (estimates sent as valid),
    ``sent_invalid``, ``suppressed`` (nothing sent: rate limit or silent
    policy), ``sentences_sent``.
    """

    name = "nmea"  # how the pipeline counts this output

    def __init__(self, transport: Transport, datum: Datum,
                 settings: NmeaSettings = NmeaSettings(), rate_hz: float | None = None) -> None:
        if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"NMEA rate_hz {rate_hz} must be > 0 (or None: every estimate)")
        self.transport = transport
        self.datum = datum
        self.settings = settings
        self.period_s = 0.0 if rate_hz is None else 1.0 / rate_hz
        self.sent = 0
        self.sent_invalid = 0
        self.suppressed = 0
        self.sentences_sent = 0
        self._last_sent_s: float | None = None

    def tick(self, now_s: float) -> None:
        """Nothing periodic: NMEA goes out with the estimates."""

    def send_estimate(self, est: NavEstimate) -> bool:
        """Send ``est``; True if a valid position went out."""
        t = est.t_s
        last = self._last_sent_s
        # 1 ms slack so a 10 Hz camera is not thinned by jitter at rate_hz=10
        if last is not None and math.isfinite(t) and last <= t < last + self.period_s - 1e-3:
            self.suppressed += 1
            return False
        sentences = nmea_sentences(est, self.datum, self.settings)
        if not sentences:
            self.suppressed += 1
            return False
        for s in sentences:
            self.transport.write(s.encode("ascii"))
        self.sentences_sent += len(sentences)
        self._last_sent_s = t
        valid = is_valid(est)
        if valid:
            self.sent += 1
        else:
            self.sent_invalid += 1
        return valid
