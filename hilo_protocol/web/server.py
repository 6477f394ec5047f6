"""A small HTTP server for the feedback page: the page itself and a Server-Sent Events stream.

Standard library only (:class:`http.server.ThreadingHTTPServer`, a thread per browser).

- ``GET /``: the page (``static/feedback.html``, one file, no build step, no internet).
- ``GET /events``: ``text/event-stream``. On connecting: ``event: path`` (the reference
  path, the dead band and the page's options, once), then ``event: frame`` (JSON of
  :meth:`FeedbackState.frame`) at ``rate_hz``, and a comment line every second when
  there is nothing new. ``EventSource`` reconnects by itself (``retry: 1000``).
- ``GET /state.json``: the latest frame, for a quick look with ``curl``.

Nothing the browser does can hold up the engine. The engine's observer callbacks only
append to the state's inbox; one ticker thread builds a frame per tick, encodes it once
and offers it to every client's queue of :data:`QUEUE_FRAMES`, which drops the oldest
frame when full (a slow browser sees fewer, newer frames). Each client's thread writes
its queue to its socket with a :data:`WRITE_TIMEOUT_S` timeout, so a browser that stops
reading is dropped and a vanished one ends with an error on its own thread only.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import json
import logging
import socket
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from types import TracebackType
from typing import Any

from hilo_protocol.errors import UserError
from hilo_protocol.web.state import FeedbackState

log = logging.getLogger(__name__)

#: Frames a client's queue holds; older ones are dropped for newer ones.
QUEUE_FRAMES = 2
#: A client whose socket accepts nothing for this long is disconnected.
WRITE_TIMEOUT_S = 5.0
#: Bytes of kernel send buffer per stream (Linux doubles it): about half a second of frames.
SEND_BUFFER = 16 * 1024
#: Longest :meth:`FeedbackServer.stop` lets the last frame take to reach the browsers.
FLUSH_S = 0.5
#: Seconds between keep-alive comments on a quiet stream.
KEEPALIVE_S = 1.0


def sse(event: str, data: dict[str, Any]) -> bytes:
    """One Server-Sent Event: ``event: NAME`` and a one-line JSON ``data`` field."""
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


def page_html() -> bytes:
    """The feedback page shipped in the package."""
    return resources.files("hilo_protocol.web").joinpath("static/feedback.html").read_bytes()


class _Client:
    """One browser's queue: the ticker offers, the client's thread takes; never blocks."""

    def __init__(self, size: int = QUEUE_FRAMES) -> None:
        self._frames: collections.deque[bytes] = collections.deque(maxlen=size)
        self._ready = threading.Condition()
        self.closed = False
        self.dropped = 0

    def offer(self, data: bytes) -> None:
        """Queue a frame, dropping the oldest one if the queue is full."""
        with self._ready:
            if len(self._frames) == self._frames.maxlen:
                self.dropped += 1
            self._frames.append(data)
            self._ready.notify()

    def take(self, timeout: float) -> bytes | None:
        """The oldest queued frame, waiting up to ``timeout`` (None: nothing, or closed)."""
        with self._ready:
            if not self._frames and not self.closed:
                self._ready.wait(timeout)
            return self._frames.popleft() if self._frames else None

    @property
    def queued(self) -> int:
        """Frames waiting to be written."""
        with self._ready:
            return len(self._frames)

    def close(self) -> None:
        """Wake the client's thread for it to finish."""
        with self._ready:
            self.closed = True
            self._ready.notify()


class _HTTPServer(ThreadingHTTPServer):
    daemon_threads = True
    block_on_close = False  # stop() never waits for a browser
    feedback: FeedbackServer


class _Handler(BaseHTTPRequestHandler):
    server: _HTTPServer
    timeout = WRITE_TIMEOUT_S  # applied to the socket: a stalled browser is dropped
    server_version = "hilo-feedback"

    def log_message(self, format: str, *args: Any) -> None:
        log.debug("feedback %s: " + format, self.client_address[0], *args)

    def do_GET(self) -> None:
        """Serve the page, the event stream or the latest frame."""
        route = self.path.split("?", 1)[0]
        feedback = self.server.feedback
        if route in ("/", "/index.html"):
            self._send(HTTPStatus.OK, "text/html; charset=utf-8", feedback.page)
        elif route == "/state.json":
            body = json.dumps({"path": feedback.state_path, "frame": feedback.latest}).encode()
            self._send(HTTPStatus.OK, "application/json", body)
        elif route == "/events":
            self._stream(feedback)
        else:
            self._send(HTTPStatus.NOT_FOUND, "text/plain; charset=utf-8", b"not found\n")

    def _send(self, status: HTTPStatus, kind: str, body: bytes) -> None:
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def _stream(self, feedback: FeedbackServer) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Accel-Buffering", "no")
        self.end_headers()
        # A small send buffer: a browser that falls behind loses frames (the queue drops
        # them) instead of the kernel storing seconds of stale ones for it.
        self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER)
        client = feedback.connect(self.connection)
        try:
            self.wfile.write(b"retry: 1000\n\n" + sse("path", feedback.state_path))
            while not client.closed:  # the latest frame first (queued by connect)
                data = client.take(KEEPALIVE_S)
                self.wfile.write(data if data is not None else b": keep-alive\n\n")
        except OSError:  # the browser went away, or stopped reading for WRITE_TIMEOUT_S
            pass
        finally:
            feedback.disconnect(client, self.connection)
            self.close_connection = True


class FeedbackServer:
    """Serves the page and streams ``state``'s frames; start it before the session.

    Use as a context manager, or :meth:`start` and :meth:`stop` (idempotent)::

        with FeedbackServer(state, "127.0.0.1", 8765) as server:
            print(server.url)
            run_session(app, observers=[state])
    """

    def __init__(self, state: FeedbackState, host: str = "127.0.0.1", port: int = 8765,
                 rate_hz: float = 30.0) -> None:
        self.state = state
        self.host = host
        self.port = port
        self.rate_hz = float(rate_hz)
        self.page = page_html()
        self.state_path = state.path_message()
        self.latest: dict[str, Any] | None = None
        self.frames_sent = 0  # frames offered to clients (one per client per tick)
        self._dropped_gone = 0  # frames dropped for clients that have disconnected
        self._clients: dict[_Client, socket.socket] = {}
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._httpd: _HTTPServer | None = None
        self._threads: list[threading.Thread] = []

    # -- life ----------------------------------------------------------------------------
    def start(self) -> FeedbackServer:
        """Listen (a :class:`UserError` if the address is unusable) and start streaming."""
        try:
            httpd = _HTTPServer((self.host, self.port), _Handler)
        except OSError as exc:
            raise UserError(self._bind_error(exc)) from None
        httpd.feedback = self
        self._httpd = httpd
        self.port = int(httpd.server_address[1])
        self._threads = [
            threading.Thread(target=httpd.serve_forever, kwargs={"poll_interval": 0.1},
                             name="feedback-http", daemon=True),
            threading.Thread(target=self._tick_loop, name="feedback-ticker", daemon=True),
        ]
        for thread in self._threads:
            thread.start()
        return self

    def _bind_error(self, exc: OSError) -> str:
        where = f"{self.host}:{self.port}"
        if exc.errno == errno.EADDRINUSE:
            return (f"feedback.port={self.port}: {where} is already in use (another session's "
                    "feedback page?) — choose another with feedback.port=N, or "
                    "feedback.port=0 for any free port")
        if exc.errno == errno.EACCES:
            return (f"feedback.port={self.port}: not allowed to listen on {where} — use a "
                    "port above 1023")
        reason = exc.strerror or str(exc)
        return f"feedback.host={self.host}: cannot listen on {where} ({reason})"

    def stop(self) -> None:
        """Send the last frame and an ``end`` event, disconnect every browser, close the port.

        The last frame (e.g. "Day complete", "Session stopped") and ``end`` get up to
        :data:`FLUSH_S` to reach the browsers, so the page keeps its last screen with
        "Session ended" (and stops reconnecting); a browser that does not take them is
        not waited for.
        """
        if self._httpd is None or self._stopping.is_set():
            return
        self._stopping.set()
        ticker = self._threads[1]
        ticker.join(timeout=2.0)
        if not ticker.is_alive():  # the state is folded on one thread at a time
            with contextlib.suppress(Exception):
                self.tick()
            # then "end": the page keeps its last screen and says the session ended
            # instead of trying to reconnect to a port that is closing
            ending = sse("end", {"mode": (self.latest or {}).get("mode")})
            with self._lock:
                clients = list(self._clients)
            for client in clients:
                client.offer(ending)
            deadline = time.monotonic() + FLUSH_S
            while time.monotonic() < deadline and self._pending():
                time.sleep(0.01)
            if self.clients:
                time.sleep(0.05)  # the frame taken last is being written
        self._httpd.shutdown()
        with self._lock:
            connections = dict(self._clients)
        for client, conn in connections.items():
            client.close()
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)  # unblocks a write to a stalled browser
        self._httpd.server_close()
        for thread in self._threads:
            thread.join(timeout=2.0)

    def __enter__(self) -> FeedbackServer:
        return self.start()

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    @property
    def url(self) -> str:
        """The page's address (for ``0.0.0.0``, this machine's name stands in)."""
        host = socket.gethostname() if self.host in ("0.0.0.0", "::", "") else self.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}/"

    @property
    def clients(self) -> int:
        """Browsers connected to the event stream now."""
        with self._lock:
            return len(self._clients)

    def _pending(self) -> bool:
        with self._lock:
            return any(c.queued for c in self._clients)

    @property
    def frames_dropped(self) -> int:
        """Frames dropped, over all clients so far, because a browser read too slowly."""
        with self._lock:
            return self._dropped_gone + sum(c.dropped for c in self._clients)

    # -- clients -------------------------------------------------------------------------
    def connect(self, conn: socket.socket) -> _Client:
        """Register a browser's stream, the latest frame queued first.

        Under the lock :meth:`tick` publishes a frame under: a browser gets each frame
        once — the latest at connecting, or from the tick that follows — never twice.
        """
        client = _Client()
        with self._lock:
            self._clients[client] = conn
            if self.latest is not None:
                client.offer(sse("frame", self.latest))
            if self._stopping.is_set():
                client.close()
        return client

    def disconnect(self, client: _Client, conn: socket.socket) -> None:
        """Forget a browser's stream."""
        client.close()
        with self._lock:
            if self._clients.pop(client, None) is not None:
                self._dropped_gone += client.dropped

    # -- the ticker ----------------------------------------------------------------------
    def _tick_loop(self) -> None:
        period = 1.0 / self.rate_hz
        due = time.monotonic()
        failed = False
        while not self._stopping.wait(max(0.0, due - time.monotonic())):
            now = time.monotonic()
            due = max(due + period, now)  # never burst to catch up
            try:
                self.tick(now)
            except Exception as exc:  # the page must never take the session down
                if not failed:
                    log.exception("feedback page: cannot build a frame (the session goes on)")
                    # journaled as observer_failed from the engine's thread (its next event)
                    self.state.ticker_failed(exc)
                failed = True

    def tick(self, now: float | None = None) -> dict[str, Any]:
        """Build one frame and offer it to every connected browser."""
        frame = self.state.frame(now)
        with self._lock:  # with connect's: each browser gets this frame once
            self.latest = frame
            clients = list(self._clients)
        if clients:
            data = sse("frame", frame)
            for client in clients:
                client.offer(data)
            self.frames_sent += len(clients)
        return frame
