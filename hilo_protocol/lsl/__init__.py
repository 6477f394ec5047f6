"""The session on Lab Streaming Layer (``lsl.enabled=true``; the ``lsl`` extra, pylsl).

- :mod:`~hilo_protocol.lsl.outlet`: :class:`LslStreams`, the observer that pushes every
  journal event as a marker and, with ``lsl.samples=true``, the joint samples.

:func:`open_streams` is what the session uses: it opens the outlets before anything of
the session is written and, with ``lsl.wait_s``, waits for a recorder (LabRecorder) to
connect to them. See ``docs/lsl.md``.
"""

from __future__ import annotations

import logging

from hilo_protocol.config.schema import AppConfig
from hilo_protocol.errors import UserError
from hilo_protocol.lsl.outlet import CHANNELS, LslStreams, marker_text, stream_names

__all__ = ["CHANNELS", "LslStreams", "marker_text", "open_streams", "stream_names"]

log = logging.getLogger(__name__)


def open_streams(app: AppConfig) -> LslStreams:
    """Open the outlets of ``app.lsl``; wait up to ``lsl.wait_s`` for their recorders.

    An outlet liblsl cannot open is a :class:`UserError` (one line, nothing written).
    """
    try:
        streams = LslStreams(app)
    except (RuntimeError, OSError, ValueError) as exc:  # what liblsl raises through pylsl
        raise UserError(f"lsl.enabled=true: the LSL outlets could not be opened "
                        f"({type(exc).__name__}: {exc}); check liblsl and its lsl_api.cfg "
                        "(docs/lsl.md), or run with lsl.enabled=false") from exc
    names = ", ".join(o.get_info().name() for o in streams.outlets)
    if app.lsl.wait_s > 0:
        log.info("LSL: waiting up to %g s for a recorder on %s", app.lsl.wait_s, names)
        alone = streams.wait_for_recorders(app.lsl.wait_s)
        if alone:
            log.warning("LSL: no recorder on %s after %g s; the session starts anyway",
                        ", ".join(alone), app.lsl.wait_s)
    log.info("LSL: streaming %s", names)
    return streams
