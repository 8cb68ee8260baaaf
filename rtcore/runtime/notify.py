"""sd_notify(3) for the daemons, without libsystemd: datagrams to ``$NOTIFY_SOCKET``.

A service manager (systemd with ``Type=notify``) passes the path of a Unix datagram socket
in ``$NOTIFY_SOCKET`` (``@name``: a socket in the abstract namespace) and, with
``WatchdogSec=``, the watchdog timeout in ``$WATCHDOG_USEC`` (and the PID it is meant for in
``$WATCHDOG_PID``). A message is newline-separated ``KEY=value`` assignments in one
datagram: ``READY=1``, ``STATUS=...``, ``WATCHDOG=1``, ``STOPPING=1``
(https://www.freedesktop.org/software/systemd/man/sd_notify.html).

``Notifier.from_environ()`` reads those; with ``$NOTIFY_SOCKET`` unset (a daemon started
from a terminal) it is disabled and every call does nothing. The socket is non-blocking: a
send that would block (the manager's queue is full) or fails (nobody listens) is dropped
and counted, never waited for and never raised, so that a notification from the control
thread cannot delay a cycle. ``watchdog_interval_ns`` is half of ``$WATCHDOG_USEC`` (0: no
watchdog asked for), the most often the daemon should send ``WATCHDOG=1``, as
sd_watchdog_enabled(3) advises.
"""

from __future__ import annotations

import contextlib
import os
import socket
from collections.abc import Mapping, MutableMapping

ENV_SOCKET, ENV_WATCHDOG_USEC, ENV_WATCHDOG_PID = "NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"


def socket_address(value: str) -> str:
    """The ``AF_UNIX`` address for a ``$NOTIFY_SOCKET`` value: a path, or ``@name`` for the
    abstract namespace (a leading NUL byte). Raises ValueError for anything else (systemd's
    ``vsock:`` addresses included: not supported here)."""
    if value.startswith("@") and len(value) > 1:
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    raise ValueError(f"${ENV_SOCKET}={value!r}: neither an absolute path nor @abstract")


def _one_line(text: str) -> str:
    # A newline would end the assignment (the rest would be read as another key).
    return " ".join(str(text).splitlines())


class Notifier:
    """Send sd_notify messages to ``address`` (None: disabled); see the module docstring.

    ``sent`` and ``dropped`` count datagrams; ``last_error`` says why the latest was dropped.
    ``problem`` is set when the environment asked for notification that cannot be given (an
    address this module does not support, a malformed ``$WATCHDOG_USEC``); the daemon logs it.
    """

    def __init__(self, address: str | None = None, *, watchdog_usec: int = 0, problem: str = ""):
        self.address = address
        self.watchdog_usec = max(int(watchdog_usec), 0) if address is not None else 0
        self.watchdog_interval_ns = self.watchdog_usec * 500   # half the timeout, in ns
        self.problem = problem
        self.sent = 0
        self.dropped = 0
        self.last_error = ""
        self._sock: socket.socket | None = None
        if address is not None:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @classmethod
    def from_environ(cls, environ: Mapping[str, str] | None = None, *, unset: bool = False) -> Notifier:
        """The notifier the environment asks for (disabled without ``$NOTIFY_SOCKET``).

        ``unset``: remove the three variables from ``environ`` (default ``os.environ``) once
        read, as sd_notify's ``unset_environment`` does, so that helper processes started later
        do not inherit them and speak for the service."""
        env = os.environ if environ is None else environ
        value = env.get(ENV_SOCKET, "")
        usec_text, pid_text = env.get(ENV_WATCHDOG_USEC, ""), env.get(ENV_WATCHDOG_PID, "")
        if unset and isinstance(env, MutableMapping):
            for key in (ENV_SOCKET, ENV_WATCHDOG_USEC, ENV_WATCHDOG_PID):
                env.pop(key, None)
        if not value:
            return cls(None)
        try:
            address = socket_address(value)
        except ValueError as exc:
            return cls(None, problem=str(exc))
        usec, problem = 0, ""
        if usec_text:
            try:
                usec = int(usec_text)
                if usec <= 0:
                    raise ValueError
            except ValueError:
                usec, problem = 0, f"${ENV_WATCHDOG_USEC}={usec_text!r} is not a positive integer: no watchdog"
            if pid_text and pid_text != str(os.getpid()):
                usec = 0          # the watchdog is another process's (sd_watchdog_enabled)
        return cls(address, watchdog_usec=usec, problem=problem)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def notify(self, *assignments: str) -> bool:
        """Send ``assignments`` (``"KEY=value"`` each) as one datagram; True if it was sent."""
        sock = self._sock
        if sock is None:
            return False
        try:
            sock.sendto("\n".join(assignments).encode("utf-8", "replace"), self.address)
        except OSError as exc:     # BlockingIOError (queue full), ECONNREFUSED, ENOENT, ...
            self.dropped += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        return self.notify("READY=1", *(() if status is None else (f"STATUS={_one_line(status)}",)))

    def status(self, text: str) -> bool:
        return self.notify(f"STATUS={_one_line(text)}")

    def watchdog(self) -> bool:
        return self.notify("WATCHDOG=1")

    def stopping(self, status: str | None = None) -> bool:
        return self.notify("STOPPING=1", *(() if status is None else (f"STATUS={_one_line(status)}",)))

    def close(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def describe(self) -> str:
        """One line for the daemon's log."""
        if not self.enabled:
            return f"no service manager ({self.problem})" if self.problem else "no service manager"
        where = "@" + self.address[1:] if self.address.startswith("\0") else self.address
        wd = (f"watchdog {self.watchdog_usec / 1e6:g} s, WATCHDOG=1 at most every "
              f"{self.watchdog_interval_ns / 1e9:g} s") if self.watchdog_usec else "no watchdog"
        return f"notify socket {where}; {wd}" + (f" ({self.problem})" if self.problem else "")
