"""The daemons' log on stderr: one line per event, as text (default) or JSON (``--log-format``).

``text``: ``rtcore run: [   1.234] what happened`` (seconds since the daemon started), as an
operator reads it in a terminal or in the journal. ``json``: one JSON object a line (RFC 8259,
no NaN: ``rtcore.jsonout``) for log shippers::

    {"time": "2026-12-01T10:00:00.123456Z", "t_s": 1.234, "level": "info", "program": "rtcore run",
     "event": "status", "msg": "cycle 1000: ...", "fields": {"cycle": 1000, ...}}

``time`` is UTC wall-clock time, ``t_s`` the seconds since start of the text form, ``level``
one of ``debug info notice warning error critical`` (syslog's), ``event`` a short name
(``docs/service.md`` lists them), ``msg`` the text line and ``fields`` the event's values.
Lines that other modules log through a plain ``log(text)`` (the CAN backend's) become events
named by ``bind``; in json mode Python's ``logging`` and ``warnings`` output (python-can's) is
turned into events too, so that every line the daemon itself writes is an object.

When stderr is the systemd journal (``$JOURNAL_STREAM`` names it), each line starts with the
level as a syslog prefix (``<4>`` for a warning), which journald strips and stores as the
entry's priority: ``journalctl -p warning -u rtcore`` then shows warnings and errors only.
"""

from __future__ import annotations

import logging
import os
import sys
import time
from datetime import UTC, datetime

from rtcore import jsonout

FORMATS = ("text", "json")
PRIORITY = {"debug": 7, "info": 6, "notice": 5, "warning": 4, "error": 3, "critical": 2}
_FROM_LOGGING = {logging.DEBUG: "debug", logging.INFO: "info", logging.WARNING: "warning",
                 logging.ERROR: "error", logging.CRITICAL: "critical"}


def add_log_format_argument(parser) -> None:
    parser.add_argument("--log-format", choices=FORMATS, default="text",
                        help="stderr as text lines (default) or one JSON object a line (time, level, "
                             "event, msg, fields) for log shippers")


def _journal_stream(stream) -> bool:
    """True when ``stream`` is the journal's stream socket ($JOURNAL_STREAM is "dev:inode")."""
    want = os.environ.get("JOURNAL_STREAM", "")
    if not want:
        return False
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return want == f"{st.st_dev}:{st.st_ino}"


def _json_fields(fields: dict) -> dict:
    out = {}
    for key, value in fields.items():
        try:
            out[key] = jsonout.json_safe(value)
        except TypeError:
            out[key] = repr(value)
    return out


class EventLog:
    """``log(text, event=..., level=..., **fields)``: one line on stderr (see the module docstring).

    ``stream`` None: ``sys.stderr`` at the time of each call. Called with text alone (as the
    CAN backend does) the event is ``message`` at level ``info``.
    """

    def __init__(self, prefix: str = "rtcore run:", *, fmt: str = "text", stream=None):
        if fmt not in FORMATS:
            raise ValueError(f"log format {fmt!r}: one of {', '.join(FORMATS)}")
        self.prefix = prefix
        self.program = prefix.rstrip(":")
        self.fmt = fmt
        self.stream = stream
        self.t0 = time.monotonic()
        self.journal = _journal_stream(stream if stream is not None else sys.stderr)
        self._handler: logging.Handler | None = None

    def __call__(self, text: str, event: str = "message", level: str = "info", **fields) -> None:
        t_s = time.monotonic() - self.t0
        if self.fmt == "json":
            line = jsonout.dumps({
                "time": datetime.now(UTC).isoformat(timespec="microseconds").replace("+00:00", "Z"),
                "t_s": round(t_s, 6), "level": level, "program": self.program, "event": event,
                "msg": text, "fields": _json_fields(fields)})
        else:
            line = f"{self.prefix} [{t_s:8.3f}] {text}"
        if self.journal:
            line = f"<{PRIORITY.get(level, 6)}>{line}"
        print(line, file=self.stream if self.stream is not None else sys.stderr, flush=True)

    def bind(self, event: str, level: str = "info"):
        """A plain ``log(text)`` for another module, its lines logged as ``event``."""
        def log(text: str) -> None:
            self(text, event=event, level=level)
        return log

    # -- Python's logging and warnings, in json mode --------------------------------------
    def capture_python_logging(self) -> None:
        """json mode: records of Python's ``logging`` at WARNING and above (python-can's) and
        ``warnings`` as events (``python_log``), instead of text lines from logging's
        last-resort handler. ``release_python_logging`` undoes it."""
        if self.fmt != "json" or self._handler is not None:
            return
        log = self

        class _Handler(logging.Handler):
            def emit(self, record):
                try:
                    log(record.getMessage(), event="python_log",
                        level=_FROM_LOGGING.get(record.levelno, "warning"), logger=record.name)
                except Exception:  # noqa: BLE001  logging must not raise into the caller
                    self.handleError(record)

        self._handler = _Handler(logging.WARNING)
        logging.getLogger().addHandler(self._handler)
        logging.captureWarnings(True)

    def release_python_logging(self) -> None:
        if self._handler is not None:
            logging.getLogger().removeHandler(self._handler)
            logging.captureWarnings(False)
            self._handler = None
