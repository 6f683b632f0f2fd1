"""The live view: a Foxglove WebSocket server that carries the run log's channels while the robot
drives (``cfu-onboard --live [PORT]``, the ``live:`` section; docs/design.md, "Live view").

The same channels as the MCAP run log (:mod:`onboard.channels`: topics, ROS 2 types, REP-103
frames), advertised with schema encoding ``ros2msg`` and message encoding ``cdr``, so a viewer
gets the bytes the log holds. Open it in Foxglove (or Lichtblick): *Open connection > Foxglove
WebSocket* ``ws://127.0.0.1:8765``, then *Import layout* ``config/foxglove-layout.json``.

The control loop never waits for it:

* the loop only hands each run-log record over (:meth:`LiveView.offer`, the run log's subscriber):
  one slot per record kind under a lock held for a dict assignment, the newest record replacing an
  unpublished one (counted in ``dropped``); nothing is queued, nothing is converted there;
* a publisher thread ("live", at a lower OS priority) takes the slots at most ``max_rate_hz`` times
  a second, converts the records (``channels.messages`` / ``channels.encode``) for the channels a
  viewer subscribes to, and logs them to the server; without a viewer it converts nothing;
* the server (foxglove-sdk, its own threads) keeps at most ``backlog_messages`` per client and drops
  a slow client's oldest messages: ``Channel.log`` never blocks on a viewer.

A viewer that subscribes late gets the latest record of each kind again (the route and the map
are written once, at the start), like a latched ROS topic.

Bound to 127.0.0.1 unless ``live.host`` says otherwise; a host that is not a loopback address is
refused unless ``live.allow_remote`` is true (the protocol has no authentication; the server
advertises no client publishing, parameters or services: it is read-only).
"""

from __future__ import annotations

import ipaddress
import logging
import os
import threading
import time
from collections.abc import Iterable
from typing import Any

from drivers._util import RateLimitedLogger, name_os_thread

__all__ = ["LiveUnavailable", "LiveView", "is_loopback", "start_live"]

log = logging.getLogger(__name__)

#: the live view's extra (foxglove-sdk), named in the error when it is missing
INSTALL_HINT = "pip install 'cfu-onboard[live]' (foxglove-sdk)"
_NICE = 10  # the publisher's OS priority this much below the loop's: on a saturated CPU the viewer starves first


class LiveUnavailable(RuntimeError):
    """The live view cannot start: foxglove-sdk is missing, or the address cannot be served."""


def is_loopback(host: str) -> bool:
    """Whether ``host`` only serves this machine: ``localhost`` or a loopback address."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:  # a host name: it may resolve to anything
        return False


def _default_channels():
    from . import channels

    return channels.CHANNELS, channels.messages, channels.encode


class LiveView:
    """A Foxglove WebSocket server fed from the run log's records (module docstring).

    Args:
        host: the address to bind [loopback unless ``allow_remote``].
        port: the TCP port (0: any free one; :attr:`port` says which).
        max_rate_hz: how often the publisher takes the slots (per record kind at most this rate).
        allow_remote: serve a host that is not a loopback address.
        backlog_messages: the server's queue per client (its oldest data is dropped when full).
        channels: ``(CHANNELS, messages, encode)`` of :mod:`onboard.channels` (tests pass others;
            ``messages(kind, record, default_stamp_ns=...)``).
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, max_rate_hz: float = 20.0, *, allow_remote: bool = False,
                 backlog_messages: int = 256, name: str = "cfu-onboard", channels: tuple | None = None):
        if not allow_remote and not is_loopback(host):
            raise LiveUnavailable(f"live.host: {host!r} is not a loopback address: the live view has no authentication; "
                                  "set live.allow_remote: true to serve it on the network")
        if max_rate_hz <= 0:
            raise ValueError(f"max_rate_hz must be > 0, got {max_rate_hz}")
        self.host, self.requested_port, self.name = host, port, name
        self.min_interval_s = 1.0 / max_rate_hz
        self.backlog_messages = backlog_messages
        self._channel_specs = channels
        self._lock = threading.Lock()
        # kind -> (the newest record not yet published, its log time [ns] if the run log gave one)
        self._pending: dict[str, tuple[dict, int | None]] = {}
        self._latest: dict[str, tuple[dict, int | None]] = {}  # kind -> the last taken (late subscribers); publisher thread only
        self._last_ns = 0  # the latest log time published: a record without a time of its own (config, summary) gets it
        self._fresh: set[str] = set()  # topics subscribed since the last batch
        self._subscriptions = 0
        self._changed_at = time.monotonic()
        self._subscribed = threading.Condition(self._lock)
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._server: Any = None
        self._context: Any = None
        self._channels: dict[str, Any] = {}
        self._errors = RateLimitedLogger(log, 10.0)
        self.offered = 0
        self.offered_by_kind: dict[str, int] = {}
        self.dropped = 0  # records replaced before the publisher took them (newest wins)
        self.dropped_by_kind: dict[str, int] = {}
        self.published = 0  # messages logged to the server
        self.published_bytes = 0
        self.errors = 0  # records the channels could not convert

    @classmethod
    def for_config(cls, section) -> LiveView:
        """The live view of a ``live:`` section (:class:`onboard.config.LiveSection`)."""
        return cls(section.host, section.port, section.max_rate_hz, allow_remote=section.allow_remote,
                   backlog_messages=section.backlog_messages)

    # -- lifecycle ----------------------------------------------------------------------------------

    def start(self) -> LiveView:
        """Start the server (every channel advertised at once) and the publisher thread."""
        try:
            import foxglove
        except ImportError as exc:
            raise LiveUnavailable(f"--live / live.enabled: foxglove-sdk cannot be imported ({exc}): {INSTALL_HINT}") from exc
        specs, self._messages, self._encode = self._channel_specs or _default_channels()
        # This view's own channels (two views never share one), kept: a dropped context unbinds them from the server.
        self._context = context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=self.name, host=self.host, port=self.requested_port, context=context,
                                                 server_listener=_listener(self), message_backlog_size=self.backlog_messages)
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types (an address in use, a bad host)
            raise LiveUnavailable(f"live.port: cannot serve ws://{self.host}:{self.requested_port} ({exc})") from exc
        for spec in specs:
            schema = foxglove.Schema(name=spec.schema_name, encoding="ros2msg", data=spec.schema_text.encode())
            self._channels[spec.topic] = foxglove.Channel(spec.topic, schema=schema, message_encoding="cdr", context=context)
        self._thread = threading.Thread(target=self._run, name="live", daemon=True)
        self._thread.start()
        log.info("live view on %s (%d channels): Foxglove > Open connection > Foxglove WebSocket (or %s), then Import layout "
                 "config/foxglove-layout.json", self.url, len(self._channels), self._server.app_url() or "-")
        return self

    @property
    def port(self) -> int:
        """The port served (the requested one, or the one picked for 0)."""
        return int(self._server.port) if self._server is not None else self.requested_port

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    @property
    def topics(self) -> list[str]:
        return list(self._channels)

    def close(self, linger_s: float = 0.3) -> None:
        """Publish what is pending, give the server ``linger_s`` to send it (only with a viewer),
        then stop the server and the thread."""
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            if self._thread.is_alive():
                log.error("live view: the publisher did not stop within 5 s; left behind")
            self._thread = None
        if self._server is not None:
            if self._subscriptions and linger_s > 0:
                time.sleep(linger_s)
            self._server.stop()
            self._server = self._context = None
            log.info("live view closed: %s", self.stats())

    def __enter__(self) -> LiveView:
        return self.start() if self._server is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict:
        """Counters: records offered and dropped (newest wins; by kind), messages and bytes
        published, conversion errors, subscriptions now."""
        with self._lock:
            return {"offered": self.offered, "offered_by_kind": dict(self.offered_by_kind), "dropped": self.dropped,
                    "dropped_by_kind": dict(self.dropped_by_kind), "published": self.published, "published_bytes": self.published_bytes,
                    "errors": self.errors, "subscriptions": self._subscriptions}

    # -- the control loop's side --------------------------------------------------------------------

    def offer(self, kind: str, record: dict, stamp_ns: int | None = None) -> None:
        """Hand a run-log record over (the run log's subscriber, on the loop's thread): O(1), never
        blocks on the publisher or a viewer; an unpublished record of the same kind is dropped.
        ``stamp_ns``: the log time of a record without a time of its own (config, summary), as the
        run log gives it (else the latest time published)."""
        with self._lock:
            self.offered += 1
            self.offered_by_kind[kind] = self.offered_by_kind.get(kind, 0) + 1
            if kind in self._pending:
                self.dropped += 1
                self.dropped_by_kind[kind] = self.dropped_by_kind.get(kind, 0) + 1
            self._pending[kind] = (record, stamp_ns)
        self._wake.set()

    def wait_for_viewer(self, timeout_s: float, settle_s: float = 0.5) -> bool:
        """Block until a viewer has subscribed and its subscriptions stopped changing for
        ``settle_s`` (a viewer subscribes topic by topic), or ``timeout_s``; True if one did. For
        the simulators (``live.wait_for_viewer_s``): the robot never waits."""
        deadline = time.monotonic() + timeout_s
        with self._subscribed:
            while True:
                now = time.monotonic()
                if self._subscriptions and now - self._changed_at >= settle_s:
                    return True
                if now >= deadline:
                    return bool(self._subscriptions)
                wait = deadline - now if not self._subscriptions else min(deadline - now, settle_s - (now - self._changed_at))
                self._subscribed.wait(max(wait, 0.01))

    # -- the server's callbacks (through _listener, on the server's thread) --------------------------

    def _on_subscribe(self, topic: str) -> None:
        with self._subscribed:
            self._subscriptions += 1
            self._changed_at = time.monotonic()
            self._fresh.add(topic)
            self._subscribed.notify_all()
        self._wake.set()

    def _on_unsubscribe(self) -> None:
        with self._subscribed:
            self._subscriptions = max(0, self._subscriptions - 1)
            self._changed_at = time.monotonic()
            self._subscribed.notify_all()

    # -- the publisher thread -----------------------------------------------------------------------

    def _run(self) -> None:
        name_os_thread()
        try:  # Linux: this thread only, relative to the process (a niced process stays niced)
            tid = threading.get_native_id()
            os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + _NICE))
        except (AttributeError, OSError):
            pass
        while True:
            self._wake.wait(timeout=1.0)
            self._wake.clear()
            stopping = self._stop.is_set()
            with self._lock:
                pending, self._pending = self._pending, {}
                fresh, self._fresh = self._fresh, set()
            if fresh:  # a late viewer: the latest of each kind again, on the topics it just took
                for kind, (record, stamp_ns) in self._latest.items():
                    if kind not in pending:
                        self._publish(kind, record, stamp_ns, only=fresh)
            for kind, (record, stamp_ns) in pending.items():
                self._latest[kind] = (record, stamp_ns)
                self._publish(kind, record, stamp_ns)
            if stopping:
                return
            self._stop.wait(self.min_interval_s)  # the rate bound: records arriving meanwhile replace each other

    def _publish(self, kind: str, record: dict, stamp_ns: int | None, only: Iterable[str] | None = None) -> None:
        """Convert one record and log each of its messages that a viewer subscribes to."""
        wanted = {t for t, ch in self._channels.items() if ch.has_sinks() and (only is None or t in only)}
        if not wanted:
            return
        try:
            messages = self._messages(kind, record, default_stamp_ns=self._last_ns if stamp_ns is None else stamp_ns)
            out = [(self._channels[topic], stamp_ns, self._encode(topic, msg)) for topic, stamp_ns, msg in messages if topic in wanted]
        except Exception as exc:  # noqa: BLE001 - a record the channels cannot convert costs the view, never the robot
            with self._lock:
                self.errors += 1
            self._errors.log(logging.ERROR, kind, "live view: cannot convert a %r record (%s: %s)", kind, type(exc).__name__, exc)
            return
        for channel, stamp_ns, data in out:
            channel.log(data, log_time=int(stamp_ns))
            self._last_ns = max(self._last_ns, int(stamp_ns))
        with self._lock:
            self.published += len(out)
            self.published_bytes += sum(len(data) for _, _, data in out)


def _listener(view: LiveView):
    """A foxglove-sdk ServerListener telling ``view`` of subscriptions (the SDK imported here only)."""
    from foxglove.websocket import ServerListener

    class Listener(ServerListener):
        def on_subscribe(self, client, channel) -> None:
            view._on_subscribe(channel.topic)

        def on_unsubscribe(self, client, channel) -> None:
            view._on_unsubscribe()

    return Listener()


def start_live(section, run_log=None) -> LiveView | None:
    """The live view of ``section`` (``live:``) started and subscribed to ``run_log``
    (:class:`onboard.runlog.RunLog`: each record with the log time the run log gives a record
    without one, its ``clock_s``); None when ``live.enabled`` is false."""
    if not section.enabled:
        return None
    view = LiveView.for_config(section).start()
    if run_log is not None:
        def offer(kind: str, record: dict) -> None:
            clock = run_log.clock_s  # set by the loop's owner (Runtime, LockstepSim) after the run log is made
            view.offer(kind, record, None if clock is None else max(0, int(round(clock() * 1e9))))

        run_log.subscribe(offer)
    return view
