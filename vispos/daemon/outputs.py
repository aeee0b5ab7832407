"""The daemon's output side: NavEstimate records from the filter thread to the bridges.

One side of :class:`vispos.daemon.runner.Daemon` (a mixin: it shares the daemon's state,
queues and counters, which ``Daemon.__init__`` sets up). In: the estimates the filter thread
puts on the output queue (``oqueue``), and the autopilot's bytes on each bridge's link. Out:
``bridge.tick`` every 0.1 s and ``bridge.send_estimate`` per estimate on the output thread;
an estimate older than ``daemon.max_output_latency_s`` withheld as ``stale``, never sent
late; ``sent`` / ``withheld`` / ``withheld_reasons`` per output and the capture -> send
latency for the status file; a receive thread per bridge that reads its link
(``bridge.receive``); and the events an integrator needs from each MAVLink output (the delay
to set, the clock sync, the origin's confirmation) when they change.

What a newcomer may touch: how estimates reach the bridges and what is logged about the
links. The threads themselves, their start and shutdown order, are runner.py's; what a
bridge sends is the bridge's (vispos/bridges/).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from vispos.daemon.runner import _Worker


class DaemonOutputs:
    """The output-thread methods of Daemon (see the module docstring)."""

    def _output_loop(self, w: _Worker) -> None:
        next_tick = 0.0
        while not self.stop_event.is_set():
            w.beat_s = time.monotonic()
            with self.ocond:
                if not self.oqueue:
                    self.ocond.wait(0.05)
                ests = list(self.oqueue)
                self.oqueue.clear()
                seq = self.queued_seq  # the frame of the newest of them
            now = time.time()
            if now >= next_tick or ests:
                for bridge, _, _ in self.outputs:
                    try:
                        bridge.tick(now)
                    except OSError as exc:
                        self.event(f"output tick failed: {exc}", "warning")
                next_tick = now + 0.1
            for est in ests:
                self._send(est)
            if ests:
                self._fused(seq)  # sent: that frame's background search may start

    def _receive_loop(self, w: _Worker, bridge, name: str) -> None:
        """Read the autopilot as its bytes arrive: a TIMESYNC request is answered now, not
        at the next output tick (up to 0.1 s later, which made PX4's clock sync coarse)."""
        while not self.stop_event.is_set():
            w.beat_s = time.monotonic()
            try:
                bridge.receive(0.05)
            except OSError as exc:
                self.event(f"output {name}: reading the link failed: {exc}", "warning")
                self.stop_event.wait(0.5)

    def _link_events(self) -> None:
        """Log what an integrator needs from each MAVLink output when it changes: the delay
        to set (once settled), the clock sync source, the origin's confirmation."""
        for bridge, name, _ in self.outputs:
            if not hasattr(bridge, "delay_report"):
                continue
            seen = self._link_seen.setdefault(name, {})
            advice = bridge.delay_report()
            if advice is not None and advice.settled and "advice" not in seen:
                seen["advice"] = advice
                self.event(f"output {name}: set {advice.parameter} = {advice.ms} ms on the "
                           f"autopilot ({advice.basis}; capture -> send median "
                           f"{1000.0 * bridge.latency_median_s:.1f} ms, p99 "
                           f"{1000.0 * bridge.latency_p99_s:.1f} ms over {advice.samples} sends)")
            sync = bridge.clock_sync
            state = (sync.source, sync.jumps) if bridge.timesync_enabled else None
            if state is not None and state != seen.get("clock", ("none", 0)):
                rtt = "" if sync.rtt_s is None else f", round trip {1000.0 * sync.rtt_s:.2f} ms"
                off = "" if sync.offset_s is None else f", offset {sync.offset_s:+.6f} s"
                self.event(f"output {name}: clock sync {sync.source}{off}{rtt}"
                           + (f", {sync.jumps} autopilot clock jump(s)" if sync.jumps else ""))
            seen["clock"] = state
            if bridge.origin_confirmed != seen.get("origin", False):
                self.event(f"output {name}: " + (
                    f"origin confirmed by the autopilot (GPS_GLOBAL_ORIGIN "
                    f"{bridge.autopilot_origin}, sent {bridge.origins_sent} x)"
                    if bridge.origin_confirmed else
                    "origin no longer confirmed (the autopilot was silent): sending it again"))
            seen["origin"] = bridge.origin_confirmed

    def _send(self, est) -> None:
        t0 = time.perf_counter()
        age = time.time() - est.t_s
        stale = age > self.d.max_output_latency_s
        any_sent = False
        for bridge, name, _ in self.outputs:
            if stale:
                ok, reason = False, "stale"
            else:
                try:
                    ok = bridge.send_estimate(est)
                except OSError as exc:
                    ok = False
                    self.event(f"output {name}: {exc}", "warning")
                reason = None if ok else (getattr(bridge, "last_suppressed_reason", None)
                                          or f"status {est.status}")
            if ok:
                self.sent[name] += 1
                any_sent = True
            else:
                self.withheld[name] += 1
                rs = self.withheld_reasons[name]
                rs[reason or "error"] = rs.get(reason or "error", 0) + 1
        if stale != self._stale and self.outputs:  # log the start and end of a run, not each
            self._stale = stale
            if stale:
                self.event(f"estimates withheld: {age:.2f} s old > {self.d.max_output_latency_s} s"
                           f" (daemon.max_output_latency_s): the pipeline is behind", "warning")
            else:
                self.event("estimates fresh again: sending")
        if any_sent:
            self.latency.add(time.time() - est.t_s)
        self.stages["output"].add(time.perf_counter() - t0)
