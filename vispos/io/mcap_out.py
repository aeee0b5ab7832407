"""A run on Foxglove's channels: an MCAP file (``--mcap FILE``), the live view
(``vispos run --live-view``, the same channels on a WebSocket server: vispos/io/live_view.py)
or both, from one recorder (:class:`FoxgloveRecorder`): images, overlays, the rig, poses.

One timeline on the capture clock: every message's log time and header stamp is the
frame's capture time (ns). Written with foxglove-sdk's MCAP writer and Foxglove's own
schemas (protobuf), so the viewer's panels take the topics as they are. The channels, the
frames and the colours are documented in docs/foxglove.md; per recorded frame:

=========================== ============================= ===================================
topic                       schema                        when
=========================== ============================= ===================================
``/tf``                     foxglove.FrameTransforms      every frame: map -> dock (ENU ->
                                                          NED), dock -> body (the filtered
                                                          pose, when there is one), body ->
                                                          camera_left / camera_right
``/camera/<cam>/image``     foxglove.CompressedImage      every ``images.every_n_frames``-th
``/camera/<cam>/annotations`` foxglove.ImageAnnotations   with each image
``/scene``                  foxglove.SceneUpdate          every frame
``/pose``                   foxglove.PoseInFrame          each filter output
``/location``               foxglove.LocationFix          each filter output
``/vispos/filtered``        JSON (filtered.jsonl line)    each filter output
``/vispos/gates``           JSON (a gate record)          each gate record
``/vispos/status``          JSON                          every frame
=========================== ============================= ===================================
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vispos.config import Config
from vispos.errors import VisposError
from vispos.geometry import Rig, ned_from_body_rpy
from vispos.io.logs import estimate_to_dict, gate_to_dict
from vispos.io.rep103 import ENU_FROM_NED, cov_enu_from_ned, quat_xyzw_from_R
from vispos.io.view import ImageThrottle, Verdict, ellipse_ne_m, geodetic, marker_views
from vispos.records import Fix, GateRecord, NavEstimate, StereoFrame

CAMERAS = ("left", "right")
# outline colours (r, g, b, a) by verdict: what the layout's legend (docs/foxglove.md) says
COLOURS = {Verdict.FUSED: (0.15, 0.85, 0.25, 1.0), Verdict.REJECTED: (1.0, 0.2, 0.2, 1.0),
           Verdict.SEEN: (1.0, 0.8, 0.1, 1.0)}
STATUS_COLOURS = {"ok": (0.15, 0.85, 0.25, 0.9), "init": (0.2, 0.6, 1.0, 0.9),
                  "coasting": (1.0, 0.8, 0.1, 0.9), "lost": (1.0, 0.2, 0.2, 0.9)}
METHOD_COLOURS = {"stereo": (0.2, 0.6, 1.0, 0.9), "mono_left": (0.9, 0.4, 1.0, 0.9),
                  "mono_right": (1.0, 0.6, 0.2, 0.9), "multi": (1.0, 1.0, 1.0, 0.9)}
GATE_SCHEMA = {"type": "object", "title": "vispos gate record (docs/formats.md, filtered.jsonl)",
               "properties": {"t_s": {"type": "number"}, "marker_id": {},
                              "method": {"type": "string"}, "accepted": {"type": "boolean"},
                              "nis": {"type": ["number", "null"]},
                              "threshold": {"type": ["number", "null"]},
                              "reason": {"type": "string"}}}
FILTERED_SCHEMA = {"type": "object", "title": "vispos filter output (docs/formats.md, filtered.jsonl)"}
STATUS_SCHEMA = {"type": "object", "title": "vispos frame status (docs/foxglove.md)",
                 "properties": {"t_s": {"type": "number"}, "frame_index": {},
                                "status": {"type": ["string", "null"]},
                                "reset_counter": {}, "fixes": {"type": "integer"},
                                "fused": {"type": "integer"}, "rejected": {"type": "integer"},
                                "redundant": {"type": "integer"}}}


def ns(t_s: float) -> int:
    """Capture time (s) -> MCAP log time (ns, >= 0)."""
    return max(0, int(round(t_s * 1e9)))


def frame_status(t_s: float, index: int | None, fixes: list[Fix], gates: list[GateRecord],
                 est: NavEstimate | None) -> dict:
    """The ``/vispos/status`` message of one frame (counts of its gate records)."""
    fused = sum(g.accepted for g in gates)
    redundant = sum(1 for g in gates if not g.accepted and g.reason.startswith("redundant"))
    return {"t_s": float(t_s), "frame_index": index,
            "status": None if est is None else est.status,
            "reset_counter": None if est is None else int(est.reset_counter),
            "fixes": len(fixes), "fused": int(fused), "redundant": redundant,
            "rejected": len(gates) - int(fused) - redundant}


class _Channels:
    """The channels of one sink (a foxglove.Context: an MCAP file or the live server), each
    topic above, built the same way for every sink."""

    def __init__(self, ctx, cams: list[str]):
        from foxglove import channels as ch

        self.ctx = ctx
        self.tf = ch.FrameTransformsChannel("/tf", context=ctx)
        self.image = {n: ch.CompressedImageChannel(f"/camera/{n}/image", context=ctx) for n in cams}
        self.ann = {n: ch.ImageAnnotationsChannel(f"/camera/{n}/annotations", context=ctx)
                    for n in cams}
        self.scene = ch.SceneUpdateChannel("/scene", context=ctx)
        self.pose = ch.PoseInFrameChannel("/pose", context=ctx)
        self.location = ch.LocationFixChannel("/location", context=ctx)
        self.gates = self._json("/vispos/gates", "vispos.Gate", GATE_SCHEMA)
        self.filtered = self._json("/vispos/filtered", "vispos.Filtered", FILTERED_SCHEMA)
        self.status = self._json("/vispos/status", "vispos.Status", STATUS_SCHEMA)

    def _json(self, topic: str, name: str, schema: dict):
        import foxglove

        return foxglove.Channel(topic, context=self.ctx, message_encoding="json",
                                schema=foxglove.Schema(name=name, encoding="jsonschema",
                                                       data=json.dumps(schema).encode()))


class FoxgloveRecorder:
    """The frames of a run on Foxglove's channels, logged to an MCAP file (``mcap``: its path,
    replaced if there; complete after :meth:`close`), to the live view's WebSocket server
    (``live``: ``cfg.outputs.live_view``, started here, before the file is opened), or both;
    :meth:`record` per frame. Each sink has its own channels (the same topics and schemas)
    and its own image throttle: ``cfg.outputs.mcap.images`` for the file, on the calling
    thread; ``cfg.outputs.live_view`` for the live view, encoded by an
    :class:`~vispos.io.live_view.ImageHandoff` so the pipeline never waits for it. A message
    no sink wants (a live view nobody subscribed to) is not built. The rig, the map and the
    datum come from ``cfg``."""

    def __init__(self, cfg: Config, mcap: str | Path | None = None, live: bool = False):
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        from vispos.io.live_view import ImageHandoff, LiveServer, RateLimit

        if mcap is None and not live:
            raise ValueError("FoxgloveRecorder: give an MCAP path, live=True or both")
        self.path = None if mcap is None else Path(mcap)
        self.cfg = cfg
        self.rig = Rig.from_config(cfg)
        cams = [cam.name for cam in self.rig.cameras]
        self.live = self._live = self._writer = self._handoff = None
        self._sinks: list[_Channels] = []
        if live:  # first: a port in use stops the run before a file is written
            self._live = _Channels(foxglove.Context(), cams)
            self.live = LiveServer(cfg.outputs.live_view, self._live.ctx)
            self.live_images = ImageThrottle(cfg.outputs.live_view.images)
            self.live_rate = RateLimit(cfg.outputs.live_view.max_image_rate_hz)
            self.live_rate_skipped = 0  # images due that the rate limit held back
            self._handoff = ImageHandoff(self._live_images)
            self._sinks.append(self._live)
        if self.path is not None:
            self.images = ImageThrottle(cfg.outputs.mcap.images)
            comp = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4,
                    "none": None}[cfg.outputs.mcap.compression]
            ctx = foxglove.Context()
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                # compression_threads=0: compress on the calling thread, never on every core
                self._writer = foxglove.open_mcap(
                    self.path, allow_overwrite=True, context=ctx,
                    writer_options=MCAPWriteOptions(compression=comp, compression_threads=0,
                                                    profile=""))
            except Exception as exc:  # the SDK raises its own FoxgloveError (and OSError)
                self.close()
                raise VisposError(f"--mcap {self.path}: cannot write ({exc})") from None
            self._file = _Channels(ctx, cams)
            self._sinks.append(self._file)
        self._markers = self._marker_entity_parts()
        # what does not change from frame to frame, built once: the rig's transforms
        self._static_tf = [("map", "dock", *self._vq(ENU_FROM_NED, np.zeros(3)))] + [
            ("body", f"camera_{cam.name}", *self._vq(cam.R_body_from_cam, cam.t_body_cam_m))
            for cam in self.rig.cameras]
        self.frames = 0

    # --- message builders ------------------------------------------------------------------

    @staticmethod
    def _stamp(t_ns: int):
        from foxglove.messages import Timestamp

        return Timestamp(sec=t_ns // 1_000_000_000, nsec=t_ns % 1_000_000_000)

    @staticmethod
    def _vq(R: np.ndarray, t: np.ndarray):
        """(Vector3, Quaternion) messages of a rotation and a translation (m)."""
        from foxglove.messages import Quaternion, Vector3

        q = quat_xyzw_from_R(R)
        return (Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])))

    def _pose_msg(self, R: np.ndarray | None, t: np.ndarray):
        """A Pose message; ``R`` None: no rotation."""
        from foxglove.messages import Pose, Quaternion, Vector3

        if R is None:
            return Pose(position=Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                        orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
        v, q = self._vq(R, t)
        return Pose(position=v, orientation=q)

    @staticmethod
    def _colour(rgba):
        from foxglove.messages import Color

        return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])

    def _transform(self, stamp, parent: str, child: str, R: np.ndarray, t: np.ndarray):
        from foxglove.messages import FrameTransform

        v, q = self._vq(R, t)
        return FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                              translation=v, rotation=q)

    def _marker_entity_parts(self) -> tuple[list, list]:
        """The mapped markers as cubes (1 cm thick squares at their surveyed pose) and ids."""
        from foxglove.messages import CubePrimitive, TextPrimitive, Vector3

        cubes, texts = [], []
        for mid, m in sorted(self.rig.markers.items()):
            pose = self._pose_msg(m.R_ned_from_marker, m.center_ned_m)
            cubes.append(CubePrimitive(pose=pose, size=Vector3(x=m.size_m, y=m.size_m, z=0.01),
                                       color=self._colour((0.95, 0.95, 0.95, 1.0))))
            above = m.center_ned_m + np.array([0.0, 0.0, -0.6 * m.size_m - 0.1])
            texts.append(TextPrimitive(pose=self._pose_msg(None, above), billboard=True,
                                       font_size=14.0, scale_invariant=True,
                                       color=self._colour((1.0, 1.0, 1.0, 1.0)),
                                       text=f"marker {mid}"))
        return cubes, texts

    def _scene_msg(self, stamp, fixes: list[Fix], gates: list[GateRecord],
                   est: NavEstimate | None):
        from foxglove.messages import (
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            SceneEntity,
            SceneEntityDeletion,
            SceneUpdate,
            SpherePrimitive,
            Vector3,
        )

        cubes, texts = self._markers
        entities = [SceneEntity(timestamp=stamp, frame_id="dock", id="markers", cubes=cubes,
                                texts=texts)]
        deletions = []
        if est is not None:
            p = np.asarray(est.p_ned_m, dtype=float)
            ring = ellipse_ne_m(est.cov_ned_m2)
            colour = self._colour(STATUS_COLOURS.get(est.status, (1.0, 1.0, 1.0, 0.9)))
            line = LinePrimitive(type=LinePrimitiveLineType.LineLoop, thickness=2.0,
                                 scale_invariant=True, color=colour,
                                 points=[Point3(x=float(p[0] + dn), y=float(p[1] + de), z=float(p[2]))
                                         for dn, de in ring])
            dot = SpherePrimitive(pose=self._pose_msg(None, p),
                                  size=Vector3(x=0.08, y=0.08, z=0.08), color=colour)
            entities.append(SceneEntity(timestamp=stamp, frame_id="dock", id="estimate",
                                        lines=[line], spheres=[dot]))
        else:
            deletions.append(SceneEntityDeletion(timestamp=stamp, id="estimate"))
        accepted = {(g.t_s, g.marker_id, g.method) for g in gates if g.accepted}
        spheres = [SpherePrimitive(pose=self._pose_msg(None, np.asarray(f.p_ned_m, float)),
                                   size=Vector3(x=0.05, y=0.05, z=0.05),
                                   color=self._colour(METHOD_COLOURS.get(f.method, (1, 1, 1, 0.9))))
                   for f in fixes if f.p_ned_m is not None
                   and (f.t_s, f.marker_id, f.method) in accepted]
        entities.append(SceneEntity(timestamp=stamp, frame_id="dock", id="fused_fixes",
                                    spheres=spheres))
        return SceneUpdate(deletions=deletions, entities=entities)

    def _annotations_msg(self, stamp, camera: str, scale: float, fixes: list[Fix],
                         gates: list[GateRecord], est: NavEstimate | None):
        from foxglove.messages import (
            ImageAnnotations,
            Point2,
            PointsAnnotation,
            PointsAnnotationType,
            TextAnnotation,
        )

        points, texts = [], []
        for v in marker_views(fixes, gates, camera):
            c = (v.corners_px + 0.5) * scale  # pixel centres -> image-corner coordinates
            colour = self._colour(COLOURS[v.verdict])
            points.append(PointsAnnotation(timestamp=stamp, type=PointsAnnotationType.LineLoop,
                                           points=[Point2(x=float(x), y=float(y)) for x, y in c],
                                           outline_color=colour, thickness=2.0))
            top = c[np.argmin(c[:, 1])]
            texts.append(TextAnnotation(timestamp=stamp, position=Point2(x=float(top[0]),
                                                                         y=float(top[1] - 6.0)),
                                        text=v.label, font_size=14.0, text_color=colour,
                                        background_color=self._colour((0.0, 0.0, 0.0, 0.6))))
        status = "no estimate" if est is None else f"{est.status} (reset {est.reset_counter})"
        texts.append(TextAnnotation(timestamp=stamp, position=Point2(x=8.0, y=20.0),
                                    text=f"{camera}: {status}", font_size=16.0,
                                    text_color=self._colour((1.0, 1.0, 1.0, 1.0)),
                                    background_color=self._colour((0.0, 0.0, 0.0, 0.6))))
        return ImageAnnotations(points=points, texts=texts)

    # --- per frame ---------------------------------------------------------------------------

    def _log(self, channel: str, build, t_ns: int) -> None:
        """Log ``build()`` on the ``channel`` attribute of every sink that wants it (built
        once, only when one does: the live view's channels want nothing until subscribed)."""
        chans = [getattr(s, channel) for s in self._sinks]
        chans = [c for c in chans if c.has_sinks()]
        if chans:
            msg = build()
            for c in chans:
                c.log(msg, log_time=t_ns)

    def _camera_images(self, frame: StereoFrame):
        """(camera, image, capture time s) of each image of ``frame`` this rig has."""
        return [(name, img, t_img) for name, img, t_img in
                (("left", frame.left, frame.t_left_s), ("right", frame.right, frame.t_right_s))
                if img is not None and t_img is not None and name in self._sinks[0].image]

    def _log_images(self, chans: _Channels, throttle: ImageThrottle, t_ns: int, images,
                    fixes: list[Fix], gates: list[GateRecord], est: NavEstimate | None) -> None:
        """Encode each image (JPEG, ``throttle``'s size and quality) and log it with its overlay."""
        from foxglove.messages import CompressedImage

        for name, img, t_img in images:
            data, scale = throttle.encode(img)
            img_stamp = self._stamp(ns(t_img))
            chans.image[name].log(CompressedImage(timestamp=img_stamp, frame_id=f"camera_{name}",
                                                  data=data, format="jpeg"), log_time=t_ns)
            chans.ann[name].log(self._annotations_msg(img_stamp, name, scale, fixes, gates, est),
                                log_time=t_ns)

    def _live_images(self, item) -> None:
        """The live view's image worker (ImageHandoff): encode and log one frame's images."""
        self._log_images(self._live, self.live_images, *item)

    def _offer_live_images(self, t_ns: int, frame: StereoFrame, fixes: list[Fix],
                           gates: list[GateRecord], est: NavEstimate | None) -> None:
        """Hand the frame's images to the live view's worker when due: every n-th frame, within
        the rate limit, and only if a viewer subscribed to an image channel."""
        wanted = any(self._live.image[n].has_sinks() or self._live.ann[n].has_sinks()
                     for n in self._live.image)
        if not (self.live_images.due() and wanted):
            return
        if not self.live_rate.allow():
            self.live_rate_skipped += 1
            return
        # copies: a camera driver may reuse its buffers while the worker encodes
        images = [(n, img.copy(), t) for n, img, t in self._camera_images(frame)]
        self._handoff.offer((t_ns, images, list(fixes), list(gates), est))

    def record(self, t_s: float, fixes: list[Fix], gates: list[GateRecord],
               est: NavEstimate | None, frame: StereoFrame | None = None,
               index: int | None = None) -> None:
        """One processed frame at capture time ``t_s`` (s): its fixes, the filter's gate
        records and output (None: none), and its images when ``frame`` carries them."""
        from foxglove.messages import FrameTransform, FrameTransforms, LocationFix, PoseInFrame
        from foxglove.messages import LocationFixPositionCovarianceType as CovType

        t_ns = ns(t_s)
        stamp = self._stamp(t_ns)
        self.frames += 1
        R_ned_body = None if est is None else ned_from_body_rpy(est.roll_rad, est.pitch_rad,
                                                                 est.yaw_rad)

        def tf():
            tfs = [FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                                  translation=v, rotation=q)
                   for parent, child, v, q in self._static_tf]
            if est is not None:
                tfs.insert(1, self._transform(stamp, "dock", "body", R_ned_body, est.p_ned_m))
            return FrameTransforms(transforms=tfs)

        self._log("tf", tf, t_ns)
        if frame is not None:
            if self._writer is not None and self.images.due():
                self._log_images(self._file, self.images, t_ns, self._camera_images(frame),
                                 fixes, gates, est)
            if self._handoff is not None:
                self._offer_live_images(t_ns, frame, fixes, gates, est)
        self._log("scene", lambda: self._scene_msg(stamp, fixes, gates, est), t_ns)
        for g in gates:
            self._log("gates", lambda g=g: gate_to_dict(g)["gate"], t_ns)
        if est is not None:
            self._log("pose", lambda: PoseInFrame(timestamp=stamp, frame_id="dock",
                                                  pose=self._pose_msg(R_ned_body, est.p_ned_m)),
                      t_ns)

            def location():
                lat, lon, alt = geodetic(est.p_ned_m, self.cfg.datum)
                cov = cov_enu_from_ned(est.cov_ned_m2)
                return LocationFix(timestamp=stamp, frame_id="body", latitude=lat,
                                   longitude=lon, altitude=alt,
                                   position_covariance=[float(v) for v in cov.ravel()],
                                   position_covariance_type=CovType.Known)

            self._log("location", location, t_ns)
            self._log("filtered", lambda: estimate_to_dict(est), t_ns)
        self._log("status", lambda: frame_status(t_s, index, fixes, gates, est), t_ns)

    def live_summary(self) -> str | None:
        """One line on what the live view did (None: no live view)."""
        if self.live is None:
            return None
        h = self._handoff
        text = (f"live view {self.live.url}: {self.live.viewers} viewer(s); images of "
                f"{h.done} frames sent, {h.dropped} dropped (encoder busy), "
                f"{self.live_rate_skipped} held back by outputs.live_view.max_image_rate_hz")
        if h.failed:
            text += f", {h.failed} failed ({h.last_error})"
        if self.live.stop_pending:
            text += ("; a viewer that does not read holds the server's shutdown (left to "
                     "finish in the background)")
        return text

    def close(self) -> None:
        """Finish the live images waiting, stop the server, complete the MCAP file."""
        if self._handoff is not None:
            self._handoff.close()
        if self.live is not None:
            self.live.stop()
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def McapRecorder(path: str | Path, cfg: Config) -> FoxgloveRecorder:
    """A FoxgloveRecorder writing only the MCAP file ``path`` (``--mcap FILE``)."""
    return FoxgloveRecorder(cfg, mcap=path)
