"""The rich live console: an engine observer drawing the screen, the keyboard its operator.

:class:`LiveConsole` only observes the engine's events and samples and hands the engine
commands through its :attr:`LiveConsole.operator`; the engine runs the same without it.
:func:`run_live` is what the CLI calls for ``console=rich`` (or ``auto`` on a terminal).
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager

from rich.console import Console
from rich.layout import Layout
from rich.live import Live

from hilo_protocol.config.schema import AppConfig
from hilo_protocol.console.control import REVIEW_TIMEOUT_S, KeyOperator
from hilo_protocol.console.keys import KeyReader, cbreak
from hilo_protocol.console.state import SessionView
from hilo_protocol.console.summary import day_summary
from hilo_protocol.console.view import screen
from hilo_protocol.core_types import SampleBlock
from hilo_protocol.day_plan import DayPlan, Step
from hilo_protocol.engine.observers import Observer
from hilo_protocol.storage.journal import Event, read_journal

#: Screen refreshes a second.
REFRESH_HZ = 8


class _ViewLogHandler(logging.Handler):
    """Log records into the view while the screen is up; warnings kept for afterwards."""

    def __init__(self, view: SessionView) -> None:
        super().__init__(logging.INFO)
        self.view = view
        self.kept: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        message = record.getMessage()
        if record.levelno >= logging.WARNING:
            self.kept.append(record)
            self.view.warn(message)
        else:
            with self.view.lock:
                self.view.messages.append(f"{self.formatter_time(record)} {message}")

    @staticmethod
    def formatter_time(record: logging.LogRecord) -> str:
        return logging.Formatter().formatTime(record, "%H:%M:%S")


class LiveConsole:
    """The operator's screen for one session (an engine observer).

    ``keys_fd`` is the terminal to read keys from (None: no keyboard, prompts continue at
    once and trials are accepted). Use it as::

        console = LiveConsole(app, plan, history, folder, keys_fd=sys.stdin.fileno())
        with console.running():
            run_session(app, observers=[console], operator=console.operator)
    """

    #: The name an ``observer_failed`` event gives it.
    observer_name = "live console"

    def __init__(self, app: AppConfig, plan: DayPlan, history: list[Event] | None = None,
                 data_folder: str = "", console: Console | None = None,
                 keys_fd: int | None = None, review_timeout_s: float = REVIEW_TIMEOUT_S,
                 screen: bool = True) -> None:
        self.view = SessionView(app, plan, history, data_folder)
        self.operator = KeyOperator(self.view, review_timeout_s, interactive=keys_fd is not None)
        self.console = console or Console()
        self.keys_fd = keys_fd
        self.screen = screen

    def on_event(self, event: Event) -> None:
        """Fold a journaled event into the screen."""
        self.view.on_event(event)

    def on_samples(self, step: Step, block: SampleBlock) -> None:
        """Fold a block of samples into the live figures."""
        self.view.on_samples(step, block)

    def render(self) -> Layout:
        """The screen as it is now."""
        size = self.console.size
        return screen(self.view, size.height, size.width)

    @contextmanager
    def running(self) -> Iterator[LiveConsole]:
        """Draw the screen and read keys for the block; the terminal is always restored.

        While the screen is up, the package's log lines go into it (warnings into the
        warnings panel); the warnings are printed again, normally, once it is gone.
        """
        logger = logging.getLogger("hilo_protocol")
        saved = logger.handlers[:]
        handler = _ViewLogHandler(self.view)
        logger.handlers[:] = [handler]
        try:
            with ExitStack() as stack:
                if self.keys_fd is not None:
                    stack.enter_context(cbreak(self.keys_fd))
                    stack.enter_context(KeyReader(self.keys_fd, self.operator.key))
                stack.enter_context(Live(get_renderable=self.render, console=self.console,
                                         screen=self.screen, refresh_per_second=REFRESH_HZ,
                                         redirect_stdout=True, redirect_stderr=True))
                yield self
        finally:
            logger.handlers[:] = saved
            for record in handler.kept:
                logger.handle(record)


def run_live(app: AppConfig, force_terminal: bool = False,
             observers: list[Observer] | None = None) -> int:
    """Run the configured day under the live console; print the day's summary after it.

    ``observers`` watch the session beside the console (e.g. the feedback page).
    """
    from hilo_protocol.engine.session import prepare, run_session

    prep = prepare(app)
    console = Console(force_terminal=True if force_terminal else None)
    if app.day in prep.progress.days_completed:
        code = run_session(app)
    else:
        keys = sys.stdin.fileno() if sys.stdin is not None and sys.stdin.isatty() else None
        live = LiveConsole(app, prep.plan, read_journal(prep.folder.journal).events,
                           str(prep.folder.root), console, keys_fd=keys)
        live.view.feedback_url = next((url for o in observers or []
                                       if (url := getattr(o, "url", None))), None)
        with live.running():
            code = run_session(app, observers=[live, *(observers or [])],
                               operator=live.operator)
    events = read_journal(prep.folder.journal).events
    if events:
        console.print(day_summary(events, app.protocol.name, app.participant.id,
                                  prep.plan.day, prep.folder.root).table())
    return code
