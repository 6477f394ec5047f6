"""The participant's live visual feedback: a page in any browser, fed by the engine.

- :mod:`~hilo_protocol.web.state`: :class:`FeedbackState`, the engine observer that
  queues events and samples and folds them into frames (pose, trail, time left, score).
- :mod:`~hilo_protocol.web.server`: :class:`FeedbackServer`, the page and its
  Server-Sent Events stream (standard library only).
- ``static/feedback.html``: the page (canvas and plain JavaScript, no build step).

:func:`feedback_for` is what the CLI uses: with ``feedback.enabled=true`` it starts the
server around the session and yields the observer to attach. See ``docs/feedback.md``.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from hilo_protocol.config.schema import AppConfig
from hilo_protocol.engine.observers import Observer
from hilo_protocol.web.server import FeedbackServer
from hilo_protocol.web.state import FeedbackState, score_percent

__all__ = ["FeedbackServer", "FeedbackState", "feedback_for", "score_percent"]


@contextmanager
def feedback_for(app: AppConfig) -> Iterator[list[Observer]]:
    """The observers to attach for ``app.feedback``, its server running for the block.

    Yields ``[]`` when the feedback is off (or the day is already complete). Otherwise the
    session's checks run first (a bad config is reported before the port is opened), then
    the port is opened — a :class:`~hilo_protocol.errors.UserError` if it cannot be —
    and the server stops when the block ends, however it ends.
    """
    if not app.feedback.enabled:
        yield []
        return
    from hilo_protocol.engine.session import prepare
    from hilo_protocol.storage.journal import read_journal

    prep = prepare(app)
    if app.day in prep.progress.days_completed:
        yield []
        return
    state = FeedbackState(app, prep.plan, prep.path, read_journal(prep.folder.journal).events)
    f = app.feedback
    with FeedbackServer(state, f.host, f.port, f.rate_hz) as server:
        # logged when the session starts: in the console's messages once its screen is up
        state.announce = f"feedback page: {server.url} — open it on the participant's screen"
        state.url = server.url  # the console's header shows it
        yield [state]
