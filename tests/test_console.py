"""The operator's console, driven through its event interface and a pseudo-terminal.

In-process tests feed the console the engine's events (from a real engine on a fake
device, or synthetic ones) and render it into a rich Console writing to a StringIO; the
pty tests run the real CLI in a pseudo-terminal, read its screen and press keys.
"""

from __future__ import annotations

import io
import os
import re
import select
import signal
import struct
import subprocess
import termios
import threading
import time
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import pytest
from hydra import compose, initialize_config_dir
from rich.console import Console

from hilo_protocol import drivers
from hilo_protocol.cli import choose_console
from hilo_protocol.config.load import register_shipped_groups, validate
from hilo_protocol.console import LiveConsole, day_summary
from hilo_protocol.console.control import KeyOperator
from hilo_protocol.console.state import SessionView
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.day_plan import compile_day
from hilo_protocol.engine.operator import Command, QueueOperator
from hilo_protocol.engine.session import prepare, run_session
from hilo_protocol.errors import EXIT_INTERRUPTED
from hilo_protocol.planview import plan_lines
from hilo_protocol.storage.journal import read_journal
from tests.conftest import CLI, cli_command

ESC = re.compile(r"\x1b")
ANSI = re.compile(r"\x1b(\[[0-9;?]*[ -/]*[@-~]|\][^\x07]*\x07|[()][A-Z0-9]|[=>78])")


@pytest.fixture(autouse=True)
def fake_driver(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(drivers.BUILTIN_DRIVERS, "fake", "tests.fakes:FakeExoskeleton")


def app_for(data: Path, *overrides: str):  # type: ignore[no-untyped-def]
    register_shipped_groups()
    with initialize_config_dir(str(Path(__file__).parents[1] / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["+participant=S1", "protocol=quick",
                                           "device.driver=fake", f"data_dir={data}",
                                           *overrides])
    return validate(cfg, [])


def render(console: LiveConsole) -> str:
    """The screen as text."""
    out = console.console
    out.file = io.StringIO()
    out.print(console.render())
    return ANSI.sub("", out.file.getvalue())


def live_console(app: Any, width: int = 120, height: int = 40) -> LiveConsole:
    prep = prepare(app)
    out = Console(file=io.StringIO(), width=width, height=height, force_terminal=True,
                  color_system="truecolor")
    return LiveConsole(app, prep.plan, read_journal(prep.folder.journal).events,
                       str(prep.folder.root), out)


class Snapshots:
    """An observer that renders the console when the event it waits for arrives."""

    def __init__(self, console: LiveConsole, when: dict[tuple[str, str], str]) -> None:
        self.console, self.when, self.screens = console, when, {}

    def on_event(self, event: dict[str, Any]) -> None:
        name = self.when.get((event["event"], event.get("step", "")))
        if name is not None:
            self.screens[name] = render(self.console)

    def on_samples(self, step: Any, block: SampleBlock) -> None:
        pass


# -- the screen, from a real engine's events ---------------------------------------------
def test_screen_shows_where_the_session_is_and_how_it_goes(tmp_path: Path) -> None:
    app = app_for(tmp_path, "day=1")
    console = live_console(app)
    shots = Snapshots(console, {("trial_started", "d1/bout2/trial3"): "trial",
                                ("break_started", "d1/bout1/break"): "break",
                                ("day_completed", ""): "end"})
    assert run_session(app, observers=[console, shots], operator=console.operator) == 0
    trial = shots.screens["trial"]
    for needle in ("study quick", "participant S1", "day 1 of 2", "device sim (fake)",
                   "ASSISTING", "running: d1/bout2/trial3", "then: d1/bout2/trial4",
                   "bout 1", "7/7", "bout 2", "2/7", "validation 1", "final no_assistance",
                   "0:20 left of 0:20",  # the trial's countdown, not started yet
                   "generation 2 of 4", "σ", "mean hip", "best hip", "running…",
                   "tracking error RMS", "torque RMS", "stiffness Nm/rad", "warnings",
                   "keys:"):
        assert needle in trial, (needle, trial)
    # time left today: the rest of the plan (bout 2 from trial 3, a break, validation, final)
    assert "3:50 left of 8:00" in trial and "11:10 left of 15:20" in trial
    # this generation's first two trials show their costs, the rest are pending
    rows = [line for line in trial.splitlines() if re.search(r"│\s+[1-7]\s+\d+\s+\d+", line)]
    assert sum(bool(re.search(r"\d\.\d{4}", r)) for r in rows) == 2
    brk = shots.screens["break"]
    assert "UNLOADED (BREAK)" in brk and "running: d1/bout1/break" in brk
    assert "σ" in brk and "generation 1 of 4" in brk
    end = shots.screens["end"]
    assert "day complete" in end


def test_optimiser_panel_names_the_optimiser_and_its_recommendation(tmp_path: Path) -> None:
    app = app_for(tmp_path, "day=1", "optimizer=surrogate", "optimizer.surrogate_after=1")
    console = live_console(app)
    shots = Snapshots(console, {("trial_started", "d1/bout2/trial1"): "bout2"})
    assert run_session(app, observers=[console, shots], operator=console.operator) == 0
    screen = shots.screens["bout2"]
    assert "optimiser · surrogate" in screen
    told = next(e for e in read_journal(tmp_path / "quick" / "S1" / "journal.jsonl").events
                if e["event"] == "generation_told")
    hip, knee = told["recommended"]
    line = next(line for line in screen.splitlines() if "recommended hip" in line)
    assert f"recommended hip {hip:.0f} · knee {knee:.0f}" in line
    assert f"predicted {told['status']['predicted_cost']:.4f}" in line


def test_live_figures_are_rms_over_the_last_stride(tmp_path: Path) -> None:
    app = app_for(tmp_path, "day=1")
    plan = compile_day(app.protocol, "S1", 1, app.optimizer.popsize)
    view = SessionView(app, plan)
    step = plan.steps[0]
    view.on_event({"event": "trial_started", "step": step.id, "day": 1, "attempt": 1,
                   "stiffness": [[50.0, 50.0], [200.0, 100.0]], "time": "T"})
    n = 300  # 3 s at 100 Hz, strides of 1.2 s
    t = np.arange(n) / 100.0
    err = np.zeros((n, 2, 2))
    torque = np.zeros((n, 2, 2))
    err[:, 1, 0] = np.radians(2.0)  # right (trained) hip: 2° everywhere
    err[:, 1, 1] = np.where(t >= 1.2, np.radians(1.0), np.radians(5.0))  # knee: 1° lately
    torque[:, 1, 0] = np.where(np.arange(n) % 2 == 0, 3.0, -3.0)  # RMS 3 Nm
    view.on_samples(step, SampleBlock(t, err, err, err, torque, (t % 1.2) / 1.2))
    fig = view.live()
    assert fig.window == "last stride"
    assert fig.error_deg == pytest.approx([2.0, 1.0])
    assert fig.torque_nm[0] == pytest.approx(3.0)
    assert fig.stiffness == [[50.0, 50.0], [200.0, 100.0]]
    assert view.device_status() == "assisting"
    assert view.step_time() == pytest.approx((3.0, step.duration_s))


def test_warnings_and_a_stop_show_on_screen(tmp_path: Path) -> None:
    app = app_for(tmp_path, "day=1")
    console = live_console(app)
    console.on_event({"event": "trial_aborted", "step": "d1/bout1/trial2", "day": 1,
                      "attempt": 1, "reason": "device fault: no answer",
                      "time": "2026-01-01T10:11:12"})
    console.on_event({"event": "session_interrupted", "day": 1, "reason": "operator stop",
                      "time": "2026-01-01T10:11:13"})
    screen = render(console)
    assert "10:11:12 d1/bout1/trial2 aborted: device fault: no answer" in screen
    assert "stopped safely (operator stop)" in screen and "SAFE STATE" in screen


def test_the_screen_fits_a_small_terminal(tmp_path: Path) -> None:
    app = app_for(tmp_path, "day=1")
    console = live_console(app, width=80, height=24)
    lines = render(console).splitlines()
    assert len(lines) == 24 and all(len(line) <= 80 for line in lines)
    assert "keys:" in lines[-1] and "HILO" in lines[0]


# -- the operator's keys -----------------------------------------------------------------
def _operator(tmp_path: Path, timeout: float = 10.0) -> KeyOperator:
    app = app_for(tmp_path, "day=1")
    view = SessionView(app, compile_day(app.protocol, "S1", 1, app.optimizer.popsize))
    return KeyOperator(view, review_timeout_s=timeout)


def _in_thread(fn: Any, *args: Any) -> tuple[threading.Thread, list[Any]]:
    out: list[Any] = []
    thread = threading.Thread(target=lambda: out.append(fn(*args)), daemon=True)
    thread.start()
    return thread, out


def _until(condition: Any, timeout: float = 5.0) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.01)


def test_prompt_waits_for_enter_and_shows_it(tmp_path: Path) -> None:
    op = _operator(tmp_path)
    thread, _ = _in_thread(op.confirm, "participant ready? Enter to start bout 3")
    _until(lambda: op.view.prompt is not None)
    op.key("p")  # other keys do not answer a prompt
    time.sleep(0.2)
    assert thread.is_alive() and op.view.prompt.endswith("start bout 3")
    op.key("\n")
    thread.join(2)
    assert not thread.is_alive() and op.view.prompt is None and op.poll() is None


def test_review_accepts_rejects_and_times_out(tmp_path: Path) -> None:
    op = _operator(tmp_path, timeout=0.3)
    event = {"event": "trial_completed", "step": "d1/bout1/trial1", "cost": {"total": 1.0}}
    thread, out = _in_thread(op.review, event)
    _until(lambda: op.view.review is not None)
    op.key("r")
    thread.join(2)
    assert out == [False]
    thread, out = _in_thread(op.review, event)
    _until(lambda: op.view.review is not None)
    op.key("a")
    thread.join(2)
    assert out == [True]
    assert op.review(event) is True  # nobody answers: accepted after the timeout


def test_keys_become_commands(tmp_path: Path) -> None:
    op = _operator(tmp_path)
    plan = op.view.plan
    brk = next(s for s in plan.steps if not s.is_trial)
    op.key("s")  # no break running: nothing to skip
    assert op.poll() is None
    op.view.on_event({"event": "break_started", "step": brk.id, "day": 1,
                      "duration_s": brk.duration_s, "started_at": time.time(), "time": "T"})
    op.key("s")
    op.key("p")
    op.key("p")
    op.key("q")
    assert [op.poll() for _ in range(5)] == [Command.skip, Command.pause, Command.resume,
                                             Command.stop, None]
    assert op.view.stop_requested


def test_engine_rejects_a_reviewed_trial_and_reruns_its_candidate(tmp_path: Path) -> None:
    class RejectFirst(QueueOperator):
        reviewed: ClassVar[list[str]] = []

        def review(self, event: dict[str, Any]) -> bool:
            self.reviewed.append(event["step"])
            return len(self.reviewed) != 3

    app = app_for(tmp_path, "day=1", "protocol.review=true")
    assert run_session(app, operator=RejectFirst()) == 0
    events = read_journal(tmp_path / "quick" / "S1" / "journal.jsonl").events
    rejected = [e for e in events if e["event"] == "trial_rejected"]
    assert len(rejected) == 1 and rejected[0]["step"] == "d1/bout1/trial2"
    runs = [e for e in events if e["event"] == "trial_completed"
            and e["step"] == "d1/bout1/trial2"]
    assert [e["attempt"] for e in runs] == [1, 2]
    assert runs[0]["trained_stiffness"] == runs[1]["trained_stiffness"]
    told = next(e for e in events if e["event"] == "generation_told")
    assert told["costs"][1] == runs[1]["cost"]["total"]
    csv_steps = (tmp_path / "quick" / "S1" / "trials.csv").read_text().count(
        "d1/bout1/trial2,")
    assert csv_steps == 1


def test_reject_during_a_trial_aborts_it_and_reruns_the_candidate(tmp_path: Path) -> None:
    class RejectRunning(QueueOperator):
        sent = False

        def poll(self) -> Command | None:
            if watch.running == "d1/bout1/trial2" and not self.sent:
                self.sent = True
                return Command.reject
            return super().poll()

    class Watch:
        running = ""

        def on_event(self, event: dict[str, Any]) -> None:
            if event["event"] == "trial_started":
                self.running = event["step"]

        def on_samples(self, step: Any, block: Any) -> None:
            pass

    watch, operator = Watch(), RejectRunning()
    app = app_for(tmp_path, "day=1")
    assert run_session(app, observers=[watch], operator=operator) == 0
    events = read_journal(tmp_path / "quick" / "S1" / "journal.jsonl").events
    mine = [e for e in events if e.get("step") == "d1/bout1/trial2"]
    assert [(e["event"], e.get("attempt")) for e in mine] == [
        ("trial_started", 1), ("trial_aborted", 1), ("trial_started", 2),
        ("trial_completed", 2)]
    assert mine[1]["reason"] == "rejected by the operator"
    assert mine[0]["stiffness"] == mine[2]["stiffness"]


def test_pause_during_a_trial_holds_before_the_next_step(tmp_path: Path) -> None:
    class PauseOnce(QueueOperator):
        def __init__(self) -> None:
            super().__init__()
            self.sent = False

        def poll(self) -> Command | None:
            command = super().poll()
            if command is None and not self.sent and started.get("d1/bout1/trial3"):
                self.sent = True
                threading.Timer(0.3, self.send, (Command.resume,)).start()
                return Command.pause
            return command

    started: dict[str, bool] = {}

    class Watch:
        def on_event(self, event: dict[str, Any]) -> None:
            if event["event"] == "trial_started":
                started[event["step"]] = True

        def on_samples(self, step: Any, block: Any) -> None:
            pass

    app = app_for(tmp_path, "day=1")
    assert run_session(app, observers=[Watch()], operator=PauseOnce()) == 0
    kinds = [(e["event"], e.get("step")) for e in
             read_journal(tmp_path / "quick" / "S1" / "journal.jsonl").events]
    at = kinds.index(("trial_completed", "d1/bout1/trial3"))
    assert kinds[at + 1:at + 4] == [("session_paused", "d1/bout1/trial4"),
                                    ("session_resumed", "d1/bout1/trial4"),
                                    ("trial_started", "d1/bout1/trial4")]


# -- the summary, the plan preview and the choice of console ------------------------------
def test_summary_of_a_day(tmp_path: Path) -> None:
    app = app_for(tmp_path, "day=1")
    run_session(app)
    folder = tmp_path / "quick" / "S1"
    events = read_journal(folder / "journal.jsonl").events
    summary = day_summary(events, "quick", "S1", 1, folder)
    text = "\n".join(summary.lines())
    assert summary.complete and set(summary.validation) == {
        "no_assistance", "baseline", "best", "last_mean"}
    done = next(e for e in events if e["event"] == "day_completed")
    assert f"cost {done['best']['cost']:.4f}" in text and "best stiffness: hip" in text
    assert "last mean:" in text and str(folder) in text and "recordings/d1-session01" in text
    assert not ESC.search(text)
    rich = Console(file=io.StringIO(), width=120, force_terminal=True)
    rich.print(summary.table())
    assert "validation costs" in ANSI.sub("", rich.file.getvalue())


def test_plan_preview_lists_what_the_engine_then_does(tmp_path: Path) -> None:
    class Recorder(QueueOperator):
        asked: ClassVar[list[str]] = []

        def confirm(self, prompt: str) -> None:
            self.asked.append(prompt)

    app = app_for(tmp_path, "day=1", "protocol.prompts=[bout,validation,final]")
    lines = plan_lines(app)
    assert not (tmp_path / "quick").exists()  # nothing written
    steps = [line for line in lines if re.match(r"\d:\d\d:\d\d  ", line)]
    planned = [line.split()[1] for line in steps]
    asks = [line.split()[1] for line in steps if line.endswith("asks the operator (Enter)")]
    assert asks == ["d1/bout1/trial1", "d1/bout2/trial1", steps[-5].split()[1],
                    "d1/final/no_assistance"]
    run_session(app, operator=Recorder())
    assert len(Recorder.asked) == len(asks) and "start bout 2" in Recorder.asked[1]
    events = read_journal(tmp_path / "quick" / "S1" / "journal.jsonl").events
    ran = [e["step"] for e in events if e["event"] in ("trial_completed", "break_completed")]
    assert planned == ran
    order = [e["condition"] for e in events if e["event"] == "trial_completed"
             and e.get("phase") == "validation"]
    assert f"validation round 1: {', '.join(order)}" in lines
    assert any(line.startswith("total 0:08:00") for line in lines)


def test_plan_preview_says_what_a_resume_would_do(tmp_path: Path) -> None:
    class Stopper(QueueOperator):
        def confirm(self, prompt: str) -> None:
            self.send(Command.stop)

    app = app_for(tmp_path, "day=1")  # quick asks before each bout
    assert run_session(app, operator=Stopper()) == EXIT_INTERRUPTED
    lines = plan_lines(app)
    assert "now: resuming day 1 at bout 1, trial 1 of 7 (2 of 23 steps done)" in lines


def test_console_choice() -> None:
    piped = io.StringIO()
    assert choose_console("auto", piped, piped) == "plain"
    assert choose_console("rich", piped, piped) == "rich"
    assert choose_console("plain", piped, piped) == "plain"
    master, slave = os.openpty()
    try:
        with open(slave, "w", closefd=False) as tty:
            expected = "plain" if os.environ.get("TERM") == "dumb" else "rich"
            assert choose_console("auto", tty, tty) == expected
            assert choose_console("auto", piped, tty) == "plain"
    finally:
        os.close(master)
        os.close(slave)


# -- the real CLI: piped, and in a pseudo-terminal ------------------------------------------
def hilo(*args: str) -> list[str]:
    """The command line of a real CLI run (the installed script; the simulator device)."""
    return [*cli_command(), *args]


def env_for(cli: CLI) -> dict[str, str]:
    env = cli.env(TERM="xterm-256color")
    for key in ("COLUMNS", "LINES", "NO_COLOR", "FORCE_COLOR"):
        env.pop(key, None)
    return env


#: A very short realtime day: 2 s trials, 4 candidates, one bout, a long break to skip.
SHORT = ["+participant=S1", "protocol=quick", "optimizer.popsize=4",
         "protocol.familiarisation.duration_s=2", "protocol.familiarisation.break_after_s=0",
         "protocol.optimisation.bouts_per_day=1", "protocol.optimisation.trial_s=2",
         "protocol.optimisation.discard_s=1", "protocol.optimisation.break_s=60",
         "protocol.validation.trial_s=2", "protocol.validation.discard_s=1",
         "protocol.validation.conditions=[best,no_assistance]", "protocol.final.trial_s=2",
         "protocol.final.discard_s=1"]


def test_piped_run_has_no_control_codes_and_never_waits(cli: CLI) -> None:
    out, err = cli.cwd / "out.txt", cli.cwd / "err.txt"
    with open(out, "w") as o, open(err, "w") as e:
        proc = subprocess.Popen(hilo(*SHORT, "protocol.review=true"), cwd=cli.cwd,
                                env=env_for(cli), stdin=subprocess.PIPE, stdout=o, stderr=e)
        try:  # stdin stays open: a run that waited for a key would time out here
            assert proc.wait(timeout=60) == 0, err.read_text()
        finally:
            proc.kill()
            assert proc.stdin is not None
            proc.stdin.close()
    text = out.read_text() + err.read_text()
    assert not ESC.search(text), repr(text[:500])
    assert "prompt: participant ready? Enter to start bout 1 — continuing" in text
    assert re.search(r"^\d\d:\d\d:\d\d INFO +d1/bout1/trial1 +started", text, re.M)
    assert "day 1 complete for S1 (quick)" in out.read_text()
    assert "validation best" in out.read_text()
    plan = subprocess.run(hilo(*SHORT, "mode=plan"), cwd=cli.cwd, env=env_for(cli),
                          stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=60, check=False)
    assert plan.returncode == 0 and "now: day 1 is already complete" in plan.stdout
    assert not ESC.search(plan.stdout + plan.stderr)


class Terminal:
    """A CLI run in a pseudo-terminal: its screen as text, and keys to press."""

    def __init__(self, argv: list[str], cli: CLI, rows: int = 40, cols: int = 120) -> None:
        import fcntl

        self.master, self.slave = os.openpty()
        fcntl.ioctl(self.slave, termios.TIOCSWINSZ, struct.pack("HHHH", rows, cols, 0, 0))

        def controlling_terminal() -> None:  # so that Ctrl-C on the pty sends SIGINT
            fcntl.ioctl(0, termios.TIOCSCTTY, 0)

        self.proc = subprocess.Popen(argv, cwd=cli.cwd, env=env_for(cli), stdin=self.slave,
                                     stdout=self.slave, stderr=self.slave,
                                     start_new_session=True, preexec_fn=controlling_terminal)
        self.raw = bytearray()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while True:
            try:
                ready, _, _ = select.select([self.master], [], [], 0.1)
                if ready:
                    data = os.read(self.master, 65536)
                    if not data:
                        return
                    self.raw.extend(data)
            except OSError:
                return
            if self.proc.poll() is not None and not ready:
                return

    def mark(self) -> int:
        """Where the output is now (search after it with ``since``)."""
        return len(self.raw)

    def text(self, since: int = 0) -> str:
        """The output since ``since``, control codes stripped."""
        return ANSI.sub("", bytes(self.raw[since:]).decode("utf-8", errors="replace"))

    def wait_for(self, pattern: str, since: int = 0, timeout: float = 20.0) -> None:
        """Wait until ``pattern`` (a regex) appears on screen after ``since``."""
        end = time.monotonic() + timeout
        while not re.search(pattern, self.text(since)):
            if time.monotonic() > end or self.proc.poll() is not None:
                time.sleep(0.3)
                if re.search(pattern, self.text(since)):
                    return
                raise AssertionError(f"{pattern!r} not on screen; last output:\n"
                                     f"{self.text(since)[-3000:]}")
            time.sleep(0.05)

    def press(self, keys: str) -> None:
        """Type ``keys``."""
        os.write(self.master, keys.encode())

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait()
        os.close(self.master)
        os.close(self.slave)


def journal_of(cli: CLI) -> list[dict[str, Any]]:
    return read_journal(cli.participant("S1", "quick") / "journal.jsonl").events


@pytest.mark.slow
def test_keys_pause_skip_and_stop_safely_then_a_rerun_resumes(cli: CLI) -> None:
    term = Terminal(hilo(*SHORT, "realtime=true"), cli)
    try:
        term.wait_for(r"WAITING\s+participant ready\? Enter to start bout 1")
        term.wait_for(r"Enter\s+start")  # the keys bar says what Enter does
        term.press("\r")
        term.wait_for(r"running: d1/bout1/trial1")
        at = term.mark()
        term.press("p")
        term.wait_for(r"pause requested|PAUSED", since=at)
        term.wait_for(r"PAUSED\s+device in safe state", since=at)
        term.wait_for(r"p\s+resume", since=at)
        at = term.mark()
        term.press("p")
        term.wait_for(r"running: d1/bout1/trial2", since=at)
        term.wait_for(r"running: d1/bout1/break", since=at, timeout=20)
        term.wait_for(r"s\s+skip the rest of the break", since=at)
        at = term.mark()
        term.press("s")
        term.wait_for(r"running: d1/validation/round1/", since=at)
        term.press("q")
        assert term.proc.wait(timeout=15) == EXIT_INTERRUPTED
        time.sleep(0.2)
        after = term.text()
        assert "rerun the same command to resume" in after
        attrs = termios.tcgetattr(term.slave)  # the terminal is back in its normal mode
        assert attrs[3] & termios.ECHO and attrs[3] & termios.ICANON
    finally:
        term.close()
    events = journal_of(cli)
    kinds = [e["event"] for e in events]
    assert "session_paused" in kinds and "session_resumed" in kinds
    assert any(e["event"] == "break_completed" and e["skipped"] for e in events)
    assert kinds[-2:] == ["trial_aborted", "session_interrupted"]
    assert events[-1]["reason"] == "operator stop"
    cut = events[-2]["step"]
    # the rerun (piped: plain lines) resumes with the cut-short trial and finishes the day
    run = subprocess.run(hilo(*SHORT), cwd=cli.cwd, env=env_for(cli), stdin=subprocess.DEVNULL,
                         capture_output=True, text=True, timeout=60, check=False)
    assert run.returncode == 0, run.stderr
    assert f"resuming day 1 at {cut.split('/', 1)[1].replace('/', ', ')}" in run.stderr
    assert not ESC.search(run.stdout + run.stderr)
    events = journal_of(cli)
    redone = [e for e in events if e["event"] == "trial_completed" and e["step"] == cut]
    assert [e["attempt"] for e in redone] == [2]
    assert events[-1]["event"] == "session_ended"


def test_prompt_and_review_in_a_terminal(cli: CLI) -> None:
    args = [*(a for a in SHORT if "validation" not in a), "realtime=true",
            "protocol.validation.conditions=[baseline]", "protocol.sequence=[familiarisation]",
            "protocol.prompts=[familiarisation]", "protocol.review=true"]
    term = Terminal(hilo(*args), cli, rows=24, cols=80)
    try:
        term.wait_for(r"Enter to start familiarisation")
        term.press("\r")
        term.wait_for(r"REVIEW\s+d1/familiarisation finished")
        at = term.mark()
        term.press("r")
        term.wait_for(r"running: attempt 2 d1/famil", since=at)
        term.wait_for(r"REVIEW\s+d1/familiarisation finished", since=at)
        term.press("a")
        assert term.proc.wait(timeout=15) == 0, term.text()[-2000:]
        time.sleep(0.2)
        assert "day 1 complete" in term.text()
    finally:
        term.close()
    events = journal_of(cli)
    assert [e["attempt"] for e in events if e["event"] == "trial_rejected"] == [1]
    assert [e["attempt"] for e in events if e["event"] == "trial_completed"] == [1, 2]


def test_ctrl_c_stops_safely_and_restores_the_terminal(cli: CLI) -> None:
    # a familiarisation long enough that Ctrl-C lands in it on a busy machine too
    args = [a.replace("duration_s=2", "duration_s=60") for a in SHORT]
    term = Terminal(hilo(*args, "realtime=true"), cli, rows=30, cols=100)
    try:
        term.wait_for(r"running: d1/familiarisation")
        term.press("\x03")
        assert term.proc.wait(timeout=15) == EXIT_INTERRUPTED
        attrs = termios.tcgetattr(term.slave)
        assert attrs[3] & termios.ECHO and attrs[3] & termios.ICANON
    finally:
        term.close()
    events = journal_of(cli)
    assert [e["event"] for e in events][-2:] == ["trial_aborted", "session_interrupted"]
    assert events[-1]["reason"] == "SIGINT"
