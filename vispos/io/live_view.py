"""The live view (``vispos run --live-view``): the MCAP's channels on a Foxglove WebSocket server.

The channels and their messages are vispos/io/mcap_out.py's (one recorder, two kinds of
sink); what is here is only what a live sink needs beside them:

* :class:`LiveServer`: foxglove-sdk's WebSocket server (protocol ``foxglove.websocket.v1``)
  on ``outputs.live_view.host`` / ``port``, started before the first frame so a port in use
  stops the run before anything was processed, with the viewers it has seen;
* :class:`ImageHandoff`: a one-slot mailbox and one worker thread that JPEG-encodes and logs
  the images, so the vision thread never waits: an image that finds the slot taken
  replaces the one waiting there, which is counted as dropped;
* :class:`RateLimit`: at most ``max_image_rate_hz`` images per second of wall clock.

Every other message is logged on the pipeline's thread: the SDK queues it per viewer
(``backlog_messages``) and drops the oldest of a viewer that does not read, so a stalled
viewer costs memory up to its backlog, never time (bench/live_view.py measures it).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Generic, TypeVar

from vispos.errors import VisposError

T = TypeVar("T")


class RateLimit:
    """At most ``rate_hz`` admissions per second on ``clock`` (s, monotonic): :meth:`allow`
    admits a call when 1 / rate_hz s have passed since the last admitted one (the first is)."""

    def __init__(self, rate_hz: float, clock: Callable[[], float] = time.monotonic):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz}")
        self.period_s = 1.0 / rate_hz
        self.clock = clock
        self._last_s: float | None = None

    def allow(self) -> bool:
        now = self.clock()
        if self._last_s is not None and now - self._last_s < self.period_s:
            return False
        self._last_s = now
        return True


class ImageHandoff(Generic[T]):
    """One waiting item and one worker thread running ``work(item)`` on it.

    :meth:`offer` never blocks on the work: it puts the item in the slot, replacing (and
    counting in ``dropped``) one the worker has not taken yet. ``done`` counts finished
    items, ``failed`` items whose work raised (the last error in ``last_error``): a failing
    encoder costs images, never the run. :meth:`close` lets the worker finish what it holds
    and the waiting item, then stops it."""

    def __init__(self, work: Callable[[T], None], name: str = "vispos-live-images"):
        self._work = work
        self._cond = threading.Condition()
        self._item: T | None = None
        self._has_item = False
        self._closing = False
        self.offered = self.dropped = self.done = self.failed = 0
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def offer(self, item: T) -> None:
        with self._cond:
            if self._closing:
                return
            self.offered += 1
            if self._has_item:
                self.dropped += 1
            self._item, self._has_item = item, True
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._has_item and not self._closing:
                    self._cond.wait()
                if not self._has_item:
                    return
                item, self._item, self._has_item = self._item, None, False
            try:
                self._work(item)
                self.done += 1
            except Exception as exc:  # an image lost is counted, the run goes on
                self.failed += 1
                self.last_error = f"{type(exc).__name__}: {exc}"

    def close(self, timeout_s: float = 10.0) -> None:
        """Finish the waiting item and stop the worker (waits up to ``timeout_s`` s)."""
        with self._cond:
            self._closing = True
            self._cond.notify()
        self._thread.join(timeout_s)


class _Listener:
    """foxglove-sdk ServerListener: which viewers subscribed (called on the SDK's threads)."""

    def __init__(self):
        self.clients: set[int] = set()
        self.subscribed = threading.Event()
        self._lock = threading.Lock()

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self.clients.add(int(client.id))
        self.subscribed.set()

    def on_unsubscribe(self, client, channel) -> None:
        return None


class LiveServer:
    """foxglove-sdk's WebSocket server for ``context`` (a foxglove.Context whose channels it
    serves), started at once; ``settings``: a vispos.config.LiveViewOutput. A port in use or
    a host that cannot be bound raises VisposError naming the key."""

    def __init__(self, settings, context):
        import foxglove

        self.settings = settings
        self._listener = _Listener()
        try:
            self._server = foxglove.start_server(
                name="vispos", host=settings.host, port=settings.port, context=context,
                server_listener=self._listener, message_backlog_size=settings.backlog_messages)
        except (RuntimeError, OSError) as exc:  # the SDK raises FoxgloveError as RuntimeError
            why = str(exc).removeprefix("FoxgloveError: ")
            if "in use" in why:
                raise VisposError(
                    f"outputs.live_view.port {settings.port} on {settings.host}: already in use "
                    "(another vispos run --live-view, a daemon or a Foxglove bridge?): stop it, "
                    "or choose another port with --live-port N (0: any free port); nothing "
                    "was processed") from None
            raise VisposError(f"outputs.live_view.host {settings.host!r}, port {settings.port}: "
                              f"cannot listen ({why}); nothing was processed") from None
        self.port = int(self._server.port)
        self.stop_pending = False

    @property
    def url(self) -> str:
        host = f"[{self.settings.host}]" if ":" in self.settings.host else self.settings.host
        return f"ws://{host}:{self.port}"

    @property
    def viewers(self) -> int:
        """How many viewers (WebSocket clients) subscribed to a channel so far."""
        return len(self._listener.clients)

    def wait_for_viewer(self, timeout_s: float) -> bool:
        """Block until a viewer subscribed to a channel, at most ``timeout_s`` s: whether one did."""
        return self._listener.subscribed.wait(timeout_s)

    def stop(self, wait_s: float = 2.0) -> bool:
        """Stop the server (its viewers are disconnected); whether it finished. foxglove-sdk's
        stop waits for each connection to close, which a viewer that does not read holds
        for tens of seconds (49 s on the sample recording, bench/live_view.py): it runs on
        a thread of its own, waited for at most ``wait_s`` s; one still running then goes
        on in the background (``stop_pending``; the process ending ends it)."""
        server, self._server = self._server, None
        if server is None:
            return not self.stop_pending
        t = threading.Thread(target=server.stop, name="vispos-live-stop", daemon=True)
        t.start()
        t.join(wait_s)
        self.stop_pending = t.is_alive()
        return not self.stop_pending
