"""The participant's feedback page: its state, its server, and the page in a real browser.

- The state (``FeedbackState``) is fed synthetic events and blocks: the replay clock, the
  titles and times the page shows, the score.
- The server is read by plain HTTP clients while a real simulated session runs in this
  process: valid SSE frames arrive, a client that never reads is dropped without slowing
  the session (the same session with and without it writes the same ``trials.csv``),
  clients that close are forgotten, a port in use is one clear line before anything runs.
- The end-to-end test runs the real CLI in real time with ``feedback.enabled=true``,
  opens the page in headless Chromium (Debian's ``chromium``, driven over the DevTools
  protocol on a pipe: no extra Python package), checks what the page received and drew
  (its ``window.hiloFeedback`` record and the canvas pixels), takes a screenshot, kills
  the browser mid-trial, opens a new one, and checks the session's data equal those of
  the same session run without the page. It is skipped, saying why, without chromium;
  under CI (``CI=true``) a missing chromium fails instead.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import select
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hydra import compose, initialize_config_dir

from hilo_protocol.config.load import register_shipped_groups, validate
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.engine.session import prepare, run_session
from hilo_protocol.errors import UserError
from hilo_protocol.storage.journal import read_journal
from hilo_protocol.web import FeedbackServer, FeedbackState, feedback_for, score_percent
from hilo_protocol.web.state import inside_dead_band, leg_index, step_title
from tests.conftest import CLI

ROOT = Path(__file__).parents[1]

#: A short real-time day: one bout of four trials of ``trial_s`` and a break.
SHORT = ["protocol=quick", "protocol.sequence=[optimisation]",
         "protocol.optimisation.bouts_per_day=1", "optimizer.popsize=4",
         "protocol.optimisation.discard_s=1", "protocol.optimisation.break_s=2"]

#: The day with the page in a real browser: SHORT with a long break (see the test).
BREAK_S = 20
SHORT_PAGED = [o for o in SHORT if not o.startswith("protocol.optimisation.break_s=")]


def app_for(data: Path, *overrides: str):  # type: ignore[no-untyped-def]
    """The validated config of participant S1 with ``overrides``, data in ``data``."""
    register_shipped_groups()
    with initialize_config_dir(str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["+participant=S1", f"data_dir={data}",
                                           *overrides])
    return validate(cfg, [])


# -- the state -------------------------------------------------------------------------
def _state(tmp_path: Path, *overrides: str) -> FeedbackState:
    app = app_for(tmp_path / "data", *SHORT, "protocol.optimisation.trial_s=4", *overrides)
    prep = prepare(app)
    return FeedbackState(app, prep.plan, prep.path, [])


def _block(t0: float, n: int, leg: int, inside: bool, rate: float = 100.0) -> SampleBlock:
    t = t0 + np.arange(n) / rate
    angle = np.zeros((n, 2, 2))
    angle[:, leg, 0] = np.radians(10.0) + t  # the hip angle encodes the sample's time
    error = np.zeros((n, 2, 2)) if inside else np.full((n, 2, 2), 0.01)
    other = 1 - leg
    error[:, other, :] = 0.02  # the other leg is always outside: it must not count
    return SampleBlock(t, angle, angle + error, error, np.zeros((n, 2, 2)), np.zeros(n))


def test_score_counts_samples_inside_the_dead_band() -> None:
    assert score_percent(0, 0) is None
    assert score_percent(3, 4) == 75.0
    error = np.array([[0.0, 0.0], [0.0, 0.001], [-0.002, 0.0], [0.0, -0.0]])
    assert inside_dead_band(error).tolist() == [True, False, False, True]


def test_replay_plays_each_block_at_its_own_timestamps(tmp_path: Path) -> None:
    state = _state(tmp_path)
    leg = state.leg
    state.on_event({"event": "trial_started", "step": "d1/bout1/trial1", "attempt": 1,
                    "stiffness": [[50, 50], [200, 200]]})
    state.frame(100.0)
    state._inbox.append(("samples", 100.0, state.plan.steps[0], _block(0.0, 100, leg, True)))
    state.frame(100.0)
    # the block covers trial time 0–0.99 s; it is played from the moment it arrived
    assert state.play_time(100.0) == pytest.approx(0.0, abs=0.011)
    assert state.play_time(100.5) == pytest.approx(0.5, abs=0.011)
    assert state.play_time(105.0) == pytest.approx(0.99)  # held at its end if the next is late
    state._inbox.append(("samples", 101.0, state.plan.steps[0], _block(1.0, 100, leg, True)))
    frame = state.frame(101.25)
    assert frame["t"] == pytest.approx(1.24, abs=0.011)  # continuous across blocks
    assert frame["pose"][0] == pytest.approx(10.0 + np.degrees(frame["t"]), abs=0.01)
    assert len(frame["trail"]) == 51  # 0.5 s at 100 Hz, up to the pose
    assert frame["trail"][-1] == frame["pose"]


def test_frames_say_where_the_session_is_and_score_the_trials(tmp_path: Path) -> None:
    state = _state(tmp_path)
    leg, steps = state.leg, state.plan.steps
    frame = state.frame()
    assert (frame["mode"], frame["title"], frame["next"]) == (
        "waiting", "Get ready", "Bout 1 · Trial 1 of 4")
    state.on_event({"event": "trial_started", "step": steps[0].id, "attempt": 1,
                    "stiffness": [[50, 50], [200, 200]]})
    state.on_samples(steps[0], _block(0.0, 100, leg, False))  # discarded (discard_s = 1)
    frame = state.frame()
    assert (frame["mode"], frame["title"]) == ("trial", "Bout 1 · Trial 1 of 4")
    assert frame["score"]["current"] is None and frame["score"]["starts_in_s"] == 0
    assert frame["block"] == "bout"
    assert frame["block_left_s"] == pytest.approx(16 - 1.0, abs=0.2)  # 4 trials of 4 s
    assert frame["inside"] is False
    state.on_samples(steps[0], _block(1.0, 100, leg, True))
    state.on_samples(steps[0], _block(2.0, 100, leg, False))
    assert state.frame()["score"]["current"] == pytest.approx(50.0)
    state.on_samples(steps[0], _block(3.0, 100, leg, True))
    state.on_event({"event": "trial_completed", "step": steps[0].id, "attempt": 1,
                    "cost": {"total": 1.0}})
    frame = state.frame()
    assert frame["mode"] == "waiting" and frame["pose"] is None
    assert frame["score"] == {"current": None, "last": pytest.approx(66.7), "starts_in_s": None}
    brk = steps[-1]
    state.on_event({"event": "break_started", "step": brk.id, "duration_s": brk.duration_s,
                    "started_at": time.time()})
    frame = state.frame()
    assert (frame["mode"], frame["title"], frame["next"]) == ("break", "Break", None)
    assert 0 < frame["step_left_s"] <= 2.0
    state.on_event({"event": "day_completed", "day": 1})
    assert state.frame()["mode"] == "done"


def test_titles_and_legs(tmp_path: Path) -> None:
    app = app_for(tmp_path / "data", "protocol=paper")
    plan = prepare(app).plan
    titles = {s.id: step_title(s, plan, app.optimizer.popsize) for s in plan.steps}
    assert titles["d1/familiarisation"] == "Practice walk"
    assert titles["d1/bout3/trial5"] == "Bout 3 · Trial 5 of 7"
    assert titles["d1/bout3/break"] == "Break"
    first = plan.validation_order[0][0]
    assert titles[f"d1/validation/round1/{first}"] == "Test round 1 · Trial 1 of 4"
    assert titles["d1/final/no_assistance"] == "Final trial"
    trained = ("left", "right").index(str(app.participant.trained_leg))
    assert leg_index(app) == trained
    assert leg_index(app_for(tmp_path / "data", "feedback.leg=left")) == 0
    assert leg_index(app_for(tmp_path / "data", "feedback.leg=right")) == 1
    quiet = app_for(tmp_path / "data", "feedback.leg=left", "feedback.show_score=false")
    message = FeedbackState(quiet, plan, prepare(quiet).path).path_message()
    assert (message["leg"], message["show_score"]) == ("left", False)


@pytest.mark.parametrize(("override", "key"), [
    ("feedback.port=70000", "feedback.port"), ("feedback.port=-1", "feedback.port"),
    ("feedback.rate_hz=0", "feedback.rate_hz"), ("feedback.host=' '", "feedback.host"),
])
def test_bad_feedback_keys_are_refused(tmp_path: Path, override: str, key: str) -> None:
    with pytest.raises(UserError, match=key):
        app_for(tmp_path / "data", override)


# -- the server, read by plain HTTP clients --------------------------------------------
class SSEReader(threading.Thread):
    """Reads ``/events`` and parses every event (name, JSON data) until told to stop."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=10)
        self.sock.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\nAccept: text/event-stream\r\n\r\n")
        self.events: list[tuple[str, dict[str, Any]]] = []
        self.head = b""
        self.stop = threading.Event()
        self.error: Exception | None = None

    def run(self) -> None:
        buffer = b""
        try:
            while not self.stop.is_set():
                chunk = self.sock.recv(65536)
                if not chunk:
                    return
                buffer += chunk
                if not self.head and b"\r\n\r\n" in buffer:
                    self.head, buffer = buffer.split(b"\r\n\r\n", 1)
                while self.head and b"\n\n" in buffer:
                    raw, buffer = buffer.split(b"\n\n", 1)
                    self._parse(raw.decode())
        except OSError as exc:
            if not self.stop.is_set():
                self.error = exc
        except Exception as exc:  # a malformed frame: the test reports it
            self.error = exc

    def _parse(self, raw: str) -> None:
        name, data = "message", []
        for line in raw.split("\n"):
            if line.startswith(":") or line.startswith("retry:"):
                continue
            field, _, value = line.partition(": ")
            if field == "event":
                name = value
            elif field == "data":
                data.append(value)
            else:
                raise ValueError(f"not an SSE line: {line!r}")
        if data:
            self.events.append((name, json.loads("\n".join(data))))

    def close(self) -> None:
        self.stop.set()
        self.sock.close()


def stalled_client(port: int) -> socket.socket:
    """A client that asks for the stream and never reads a byte of it."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", port))
    sock.sendall(b"GET /events HTTP/1.1\r\nHost: x\r\n\r\n")
    return sock


def _trials_csv(app: Any) -> bytes:
    return (Path(app.data_dir) / app.protocol.name / app.participant.id / "trials.csv"
            ).read_bytes()


@pytest.mark.slow
def test_a_stalled_client_does_not_slow_the_session(tmp_path: Path) -> None:
    """The same real-time session alone, then with a reading and a stalled client."""
    overrides = [*SHORT, "protocol.optimisation.trial_s=3", "realtime=true"]
    assert run_session(app_for(tmp_path / "warm-up", *overrides[:-1])) == 0  # imports, caches
    plain = app_for(tmp_path / "alone", *overrides)
    t0 = time.monotonic()
    assert run_session(plain) == 0
    alone_s = time.monotonic() - t0

    app = app_for(tmp_path / "watched", *overrides, "feedback.enabled=true", "feedback.port=0")
    prep = prepare(app)
    state = FeedbackState(app, prep.plan, prep.path, [])
    with FeedbackServer(state, "127.0.0.1", 0, 30.0) as server:
        reader = SSEReader(server.port)
        reader.start()
        stalled = stalled_client(server.port)
        closer = SSEReader(server.port)  # reads a little, then closes mid-session
        closer.start()
        t0 = time.monotonic()
        threading.Timer(1.5, closer.close).start()
        assert run_session(app, observers=[state]) == 0
        watched_s = time.monotonic() - t0
        deadline = time.monotonic() + 5
        while (not reader.events or reader.events[-1][1].get("mode") != "done") and (
                time.monotonic() < deadline):
            time.sleep(0.02)  # the page's last frame: the day is over
        reader.close()
        reader.join(5)
        dropped = server.frames_dropped
        t_stop = time.monotonic()
    stop_s = time.monotonic() - t_stop
    stalled.close()
    print(f"\nreal-time session alone {alone_s:.2f} s, with a reading, a closing and a "
          f"stalled client {watched_s:.2f} s; {dropped} frames dropped for the stalled "
          f"client; server stopped in {stop_s:.3f} s")
    assert _trials_csv(app) == _trials_csv(plain)
    assert reader.error is None, reader.error
    names = [name for name, _ in reader.events]
    assert names[0] == "path" and names.count("path") == 1
    path = reader.events[0][1]
    assert len(path["points"]) == app.path.points and path["dead_band_deg"] == 1.0
    frames = [data for name, data in reader.events if name == "frame"]
    assert len(frames) > 30
    assert [f["seq"] for f in frames] == sorted({f["seq"] for f in frames})
    trial_frames = [f for f in frames if f["mode"] == "trial"]
    assert trial_frames and all(f["pose"] is not None for f in trial_frames[-10:])
    assert {f["title"] for f in trial_frames} >= {f"Bout 1 · Trial {i} of 4" for i in (1, 4)}
    assert any(f["mode"] == "break" for f in frames)
    assert frames[-1]["mode"] == "done"
    assert any(f["score"]["last"] is not None for f in frames)
    assert dropped > 0  # the stalled client really stalled: its frames were dropped


def test_closing_clients_and_stopping_are_clean(tmp_path: Path) -> None:
    state = _state(tmp_path)
    with FeedbackServer(state, "127.0.0.1", 0, 60.0) as server:
        with socket.create_connection(("127.0.0.1", server.port)) as page:
            page.sendall(b"GET / HTTP/1.0\r\n\r\n")
            html = b""
            while chunk := page.recv(65536):
                html += chunk
        assert b"200 OK" in html.split(b"\r\n", 1)[0] and b"hiloFeedback" in html
        readers = [SSEReader(server.port) for _ in range(3)]
        for r in readers:
            r.start()
        deadline = time.monotonic() + 10
        while any(len(r.events) < 5 for r in readers) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert server.clients == 3
        for r in readers:
            r.close()
        while server.clients and time.monotonic() < deadline:
            time.sleep(0.02)
        assert server.clients == 0
        stalled = stalled_client(server.port)
        while server.clients == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        t0 = time.monotonic()
    assert time.monotonic() - t0 < 3.0  # stop() does not wait for a stalled browser
    stalled.close()


def test_a_browser_gets_each_frame_once_whenever_it_connects(tmp_path: Path) -> None:
    """The latest frame is queued at connecting, under the lock a tick publishes under:
    a tick racing a connection can neither send its frame twice (CI once saw seq
    [2, 2, 3, …] when the stream wrote the latest frame itself after connecting) nor
    skip one. Driven by hand, without the ticker thread or a socket."""
    server = FeedbackServer(_state(tmp_path), "127.0.0.1", 0, 60.0)

    def seqs(client: Any) -> list[int]:
        out = []
        while (data := client.take(0.0)) is not None:
            out.append(json.loads(data.decode().split("data: ", 1)[1])["seq"])
        return out

    conns = [socket.socket(), socket.socket()]  # never used: connect only files them
    early = server.connect(conns[0])  # before any frame: nothing to catch up
    got: dict[str, list[int]] = {"early": seqs(early), "late": []}
    assert got["early"] == []
    server.tick()
    late = server.connect(conns[1])  # after frame 1: gets it, then what follows
    for _ in range(3):  # the browsers read between ticks (a queue holds two frames)
        got["early"] += seqs(early)
        got["late"] += seqs(late)
        server.tick()
    got["early"] += seqs(early)
    got["late"] += seqs(late)
    assert got == {"early": [1, 2, 3, 4], "late": [1, 2, 3, 4]}
    assert early.dropped == late.dropped == 0
    for conn in conns:
        conn.close()


def test_port_in_use_is_one_line_before_anything_runs(cli: CLI) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        run = cli.run("+participant=S1", "protocol=quick", "feedback.enabled=true",
                      f"feedback.port={port}", "console=plain")
    assert run.returncode == 2, run.stderr
    lines = [ln for ln in run.stderr.splitlines() if "error" in ln]
    assert len(lines) == 1 and f"feedback.port={port}" in lines[0] and "in use" in lines[0]
    assert not cli.participant("S1", "quick").exists()


@pytest.mark.alone
@pytest.mark.slow  # real time: twice (2 of many CI runs, never on an idle machine) the
# session had not ended 120 s after its Ctrl-C while every core was saturated; cause not
# found — a hang now fails with the session's log, and kills it
def test_ctrl_c_stops_the_session_and_the_server(cli: CLI) -> None:
    session = SessionProcess(cli, "+participant=S1", *SHORT, "protocol.optimisation.trial_s=30",
                             "realtime=true", "feedback.enabled=true", "feedback.port=0",
                             "console=plain")
    url = session.wait_url()
    port = int(url.rsplit(":", 1)[1].strip("/"))
    reader = SSEReader(port)
    reader.start()
    deadline = time.monotonic() + 60
    while not any(d.get("mode") == "trial" for _, d in reader.events[-3:]):
        assert time.monotonic() < deadline, session.lines
        time.sleep(0.05)
    session.proc.send_signal(signal.SIGINT)
    assert session.wait() == 130, "\n".join(session.lines)
    reader.join(10)
    assert reader.events[-1][1]["mode"] == "stopped"  # the page was told before the end
    reader.close()
    with socket.socket() as again:  # nothing listens on the port any more (a rerun's
        again.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # server can have it)
        again.bind(("127.0.0.1", port))
        again.listen()


def test_feedback_is_off_by_default(tmp_path: Path) -> None:
    app = app_for(tmp_path / "data")
    assert app.feedback.enabled is False and app.feedback.host == "127.0.0.1"
    with feedback_for(app) as observers:
        assert observers == []


# -- the page in headless Chromium ------------------------------------------------------
def chromium_binary() -> str | None:
    """Debian's chromium (or another Chromium/Chrome on the PATH)."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        found = shutil.which(name)
        if found:
            return found
    return None


def _need_chromium() -> str:
    binary = chromium_binary()
    if binary is None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail("chromium is not installed, but CI must run the browser test "
                        "(.ci/run installs it with apt-get)")
        pytest.skip("chromium is not installed (apt-get install -y chromium) — the page's "
                    "end-to-end test needs a real browser")
    return binary


class Chromium:
    """Headless Chromium driven over the DevTools protocol on a pipe (fds 3 and 4)."""

    def __init__(self, binary: str, width: int = 1920, height: int = 1080) -> None:
        self.profile = tempfile.mkdtemp(prefix="hilo-chromium-")
        to_browser_r, self._to_browser = os.pipe()
        self._from_browser, from_browser_w = os.pipe()

        def fds() -> None:
            os.dup2(to_browser_r, 3)
            os.dup2(from_browser_w, 4)

        self.proc = subprocess.Popen(
            [binary, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             "--no-first-run", "--no-default-browser-check", "--mute-audio",
             "--hide-scrollbars", f"--window-size={width},{height}",
             f"--user-data-dir={self.profile}", "--remote-debugging-pipe", "about:blank"],
            pass_fds=(3, 4), preexec_fn=fds, stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buffer = b""
        self._id = 0
        self.session: str | None = None
        self.size = (width, height)

    def call(self, method: str, params: dict[str, Any] | None = None, timeout: float = 20,
             session: bool = True) -> dict[str, Any]:
        """Send one command and wait for its answer (events in between are ignored)."""
        self._id += 1
        message: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if session and self.session is not None:
            message["sessionId"] = self.session
        os.write(self._to_browser, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\0", 1)
                answer = json.loads(raw)
                if answer.get("id") == self._id:
                    if "error" in answer:
                        raise RuntimeError(f"{method}: {answer['error']}")
                    return answer["result"]
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._from_browser], [], [], left)[0]:
                raise TimeoutError(f"chromium did not answer {method}")
            chunk = os.read(self._from_browser, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self._buffer += chunk

    def open(self, url: str) -> None:
        """Open ``url`` in a new page and attach to it."""
        target = self.call("Target.createTarget", {"url": "about:blank"}, session=False)
        attached = self.call("Target.attachToTarget",
                             {"targetId": target["targetId"], "flatten": True}, session=False)
        self.session = attached["sessionId"]
        width, height = self.size
        self.call("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": height, "deviceScaleFactor": 1, "mobile": False})
        self.call("Page.navigate", {"url": url})

    def js(self, expression: str) -> Any:
        """The JSON value of a JavaScript expression in the page."""
        result = self.call("Runtime.evaluate", {"expression": expression,
                                                "returnByValue": True})
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 30) -> Any:
        """Poll a JavaScript expression until it is truthy; its value."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            value = self.js(expression)
            if value:
                return value
            time.sleep(0.1)
        raise TimeoutError(f"page never satisfied {expression}: "
                           f"{self.js('JSON.stringify(window.hiloFeedback || null)')}")

    def screenshot(self, path: Path) -> None:
        """A PNG of the page."""
        data = self.call("Page.captureScreenshot", {"format": "png"})["data"]
        path.write_bytes(base64.b64decode(data))

    def close(self) -> None:
        """Close the browser politely."""
        try:
            self.call("Browser.close", session=False, timeout=5)
            self.proc.wait(timeout=10)
        except (OSError, RuntimeError, TimeoutError, subprocess.TimeoutExpired):
            self.kill()
        self._cleanup()

    def kill(self) -> None:
        """The browser vanishes: SIGKILL, no goodbye."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        self._cleanup()

    def _cleanup(self) -> None:
        for fd in (self._to_browser, self._from_browser):
            with contextlib.suppress(OSError):
                os.close(fd)
        shutil.rmtree(self.profile, ignore_errors=True)


class SessionProcess:
    """The real CLI in real time with the feedback page; its log read on a thread."""

    def __init__(self, cli: CLI, *args: str) -> None:
        self.proc = cli.popen(*args)
        self.lines: list[str] = []
        self.url: str | None = None
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.started = time.monotonic()
        self.ended: float | None = None

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))
            if "feedback page: http://" in line and self.url is None:
                self.url = line.split("feedback page: ", 1)[1].split(" ", 1)[0]

    def wait_url(self, timeout: float = 60) -> str:
        deadline = time.monotonic() + timeout
        while self.url is None:
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise AssertionError("no feedback URL:\n" + "\n".join(self.lines))
            time.sleep(0.05)
        return self.url

    def wait(self, timeout: float = 120) -> int:
        try:
            code = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:  # a hang: its log, every thread's stack (the
            self.proc.send_signal(signal.SIGUSR1)  # CLI's faulthandler), nothing left running
            time.sleep(2)
            self.proc.kill()
            self.proc.wait()
            self._reader.join(5)
            raise AssertionError(f"the session did not end within {timeout:g} s:\n"
                                 + "\n".join(self.lines)) from None
        self.ended = self.ended or time.monotonic()
        self._reader.join(5)
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream is not None:
                stream.close()
        return code


@pytest.fixture
def chromium() -> Iterator[str]:
    """The chromium binary, or a skip (a failure under CI) if there is none."""
    yield _need_chromium()


@pytest.mark.slow
def test_page_in_a_real_browser_during_a_realtime_session(cli: CLI, chromium: str,
                                                          tmp_path: Path) -> None:
    """Open, look, kill the browser mid-trial, reopen; the session's data are unchanged."""
    # The break is long so the day outlasts the browsers' start-ups on a loaded machine
    # (three Chromiums start in turn; the last must load before the break ends, or it
    # meets a server that has gone). It costs wall time only: the session sleeps.
    trial = ["protocol.optimisation.trial_s=6", f"protocol.optimisation.break_s={BREAK_S}"]
    session = SessionProcess(cli, "+participant=S1", *SHORT_PAGED, *trial, "realtime=true",
                             "feedback.enabled=true", "feedback.port=0", "console=plain")
    browsers: list[Chromium] = []
    try:
        url = session.wait_url()
        browser = Chromium(chromium)
        browsers.append(browser)
        browser.open(url)
        h = "window.hiloFeedback"
        browser.wait_for(f"{h} && {h}.pathDrawn > 0 && {h}.mode === 'trial' "
                         f"&& {h}.posesDrawn > 5")
        record = browser.js(f"{h}")
        assert record["pathPoints"] == record["pathDrawn"] == 1000
        assert record["pathMessages"] == 1 and record["connected"] is True
        frames_before, pose_before = record["frames"], record["lastPose"]
        time.sleep(1.0)
        record = browser.js(f"{h}")
        assert record["frames"] > frames_before + 10  # updates keep arriving (30 a second)
        assert record["lastPose"] != pose_before  # and the pose moves
        frame = record["lastFrame"]
        assert frame["title"].startswith("Bout 1 · Trial") and frame["step_left_s"] > 0
        hip, knee = record["lastPose"]
        assert -30 < hip < 60 and -10 < knee < 90  # degrees, a walking pose
        # the canvas: the pose's dot is really drawn where the page says it drew it last.
        # One evaluation (a frame drawn between two would move the dot), and only while
        # the frame shown has a pose (a break's frames have none: no dot on the canvas).
        pixel = (f"(() => {{ const f = {h}.lastFrame, xy = {h}.lastPosePx;"
                 " if (!f || !f.pose || !xy) return null; return Array.from(document"
                 ".getElementById('canvas').getContext('2d')"
                 ".getImageData(Math.trunc(xy[0]), Math.trunc(xy[1]), 1, 1).data); })()")
        deadline = time.monotonic() + 60  # a hang guard: the next trial's frames at most
        while (px := browser.js(pixel)) is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert px is not None and px[3] == 255 and px[:3] != [0, 0, 0], px
        start = browser.js(f"{h}.config.points[0]")
        assert start is not None
        text = browser.js("document.getElementById('panel').innerText")
        assert "left in this trial" in text and "left in this bout" in text
        assert "Score" in text and "This trial" in text
        browser.screenshot(tmp_path / "trial.png")
        assert (tmp_path / "trial.png").stat().st_size > 20_000
        if os.environ.get("HILO_FEEDBACK_SCREENSHOT"):
            shutil.copy(tmp_path / "trial.png", os.environ["HILO_FEEDBACK_SCREENSHOT"])

        browser.kill()  # the browser vanishes mid-trial
        time.sleep(1.0)
        again = Chromium(chromium)
        browsers.append(again)
        again.open(url)
        again.wait_for(f"{h} && {h}.pathDrawn > 0 && {h}.frames > 10")
        assert again.js(f"{h}.mode") in ("trial", "waiting", "break")
        again.close()  # closed politely this time, still mid-trial
        last = Chromium(chromium)
        browsers.append(last)
        last.open(url)
        last.wait_for(f"{h} && {h}.mode === 'break'", timeout=60)
        banner = last.js("document.getElementById('bannerMain').innerText")
        assert re.fullmatch(r"Break — 0:[0-2]\d left", banner), banner
        last.wait_for(f"{h}.mode === 'done'", timeout=60)  # the page's last words stay
        assert last.js("document.getElementById('bannerMain').innerText") == "Day complete"
        assert session.wait() == 0
        time.sleep(4)  # the server is gone; the finished day stays on the screen
        assert last.js("document.getElementById('offline').style.display") == "none"
        last.close()
    finally:
        for b in browsers:
            b.kill()
        code = session.wait()
    wall_s = (session.ended or time.monotonic()) - session.started
    assert code == 0, "\n".join(session.lines)
    data = cli.participant("S1", "quick")
    events = read_journal(data / "journal.jsonl").events
    assert not [e for e in events if e["event"] == "trial_aborted"]
    completed = [e for e in events if e["event"] == "trial_completed"]
    assert [e["n_samples"] for e in completed] == [600] * 4
    # the same day without the page (and without pacing) gives the same data
    reference = CLI(tmp_path / "reference")
    reference.cwd.mkdir()
    run = reference.run("+participant=S1", *SHORT_PAGED, *trial, "console=plain")
    assert run.returncode == 0, run.stderr
    assert (data / "trials.csv").read_bytes() == (
        reference.participant("S1", "quick") / "trials.csv").read_bytes()
    planned = 4 * 6 + BREAK_S
    print(f"\nsession with the page opened, killed and reopened: {wall_s:.1f} s wall for "
          f"{planned} s planned (process start and shutdown included)")
