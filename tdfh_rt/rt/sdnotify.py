"""The systemd notification protocol (sd_notify) with the standard library, one datagram per
message: one-off ``notify``/``ready``/``stopping``/``status``/``watchdog`` calls for the lifecycle
side, and ``Notifier``, built once at start, whose ``progress(now_ns)`` the loop calls every tick (a
prebuilt, non-blocking ``sendto`` when the watchdog interval has passed; real-time side, never
raises). Not under systemd every call is a no-op. The protocol and the watchdog: docs/realtime.md.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping

__all__ = ["Notifier", "notify", "ready", "watchdog", "stopping", "status", "watchdog_interval_s",
           "under_systemd", "socket_address"]


def socket_address(environ: Mapping[str, str] | None = None) -> str | bytes | None:
    """The address in ``$NOTIFY_SOCKET`` as ``socket.sendto()`` takes it, or None.

    ``@name`` becomes the abstract address ``b"\\0name"``. Only ``AF_UNIX`` addresses (a path or
    ``@name``) are supported; anything else (for example a ``vsock:`` address) gives None.
    """
    env = os.environ if environ is None else environ
    addr = env.get("NOTIFY_SOCKET", "")
    if addr.startswith("@") and len(addr) > 1:
        return b"\0" + os.fsencode(addr[1:])
    if addr.startswith("/"):
        return addr
    return None


def watchdog_interval_s(environ: Mapping[str, str] | None = None) -> float | None:
    """``WatchdogSec`` in seconds from ``$WATCHDOG_USEC``, or None when no watchdog is expected of us.

    When ``$WATCHDOG_PID`` is set, the watchdog is ours only if it equals ``os.getpid()``.
    """
    env = os.environ if environ is None else environ
    pid = env.get("WATCHDOG_PID")
    if pid is not None:
        try:
            if int(pid) != os.getpid():
                return None
        except ValueError:
            return None
    try:
        usec = int(env.get("WATCHDOG_USEC", ""))
    except ValueError:
        return None
    return usec / 1e6 if usec > 0 else None


def under_systemd(environ: Mapping[str, str] | None = None) -> bool:
    """True when systemd started this process (``$INVOCATION_ID`` or ``$NOTIFY_SOCKET`` is set).

    It errs on the safe side: a shell inside a systemd service also inherits ``$INVOCATION_ID``, and
    then ``--arm`` is refused there too; ``tdfh-rt ctl arm`` still works.
    """
    env = os.environ if environ is None else environ
    return bool(env.get("INVOCATION_ID") or env.get("NOTIFY_SOCKET"))


def notify(state: str, environ: Mapping[str, str] | None = None) -> bool:
    """Send one message; True when it was sent, False when not under systemd or on any error."""
    addr = socket_address(environ)
    if addr is None:
        return False
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as s:
            s.settimeout(1.0)
            return s.sendto(state.encode(), addr) > 0
    except OSError:
        return False


def ready(status_text: str | None = None) -> bool:
    """``READY=1``, with an optional ``STATUS=`` in the same datagram."""
    return notify("READY=1" + (f"\nSTATUS={status_text}" if status_text else ""))


def watchdog() -> bool:
    return notify("WATCHDOG=1")


def stopping(status_text: str | None = None) -> bool:
    return notify("STOPPING=1" + (f"\nSTATUS={status_text}" if status_text else ""))


def status(text: str) -> bool:
    """``STATUS=text``: the one-line state ``systemctl status`` shows. Newlines become spaces."""
    return notify("STATUS=" + text.replace("\n", " "))


class Notifier:
    """One open, non-blocking notification socket; create it once at start, outside the loop.

    ``enabled`` is False when not under systemd; then every method returns False at once.
    ``watchdog_interval_s`` is ``WatchdogSec`` (or None) and ``ping_interval_s`` half of it: the loop
    calls ``progress(now_ns)`` every tick, which pings at that interval. ``sent`` and ``dropped`` count datagrams.
    """

    _WATCHDOG = b"WATCHDOG=1"

    def __init__(self, environ: Mapping[str, str] | None = None):
        self.address = socket_address(environ)
        self.watchdog_interval_s = watchdog_interval_s(environ)
        self.ping_interval_s = (self.watchdog_interval_s / 2.0
                                if self.watchdog_interval_s is not None else None)
        self.sent = 0
        self.dropped = 0
        self._ping_ns: int | None = None
        self._next_ping_ns = 0
        self._sock: socket.socket | None = None
        if self.address is not None:
            try:
                self._sock = socket.socket(socket.AF_UNIX,
                                           socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)
            except OSError:
                self._sock = None
        if self._sock is not None and self.ping_interval_s is not None:
            self._ping_ns = int(self.ping_interval_s * 1e9)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def _try(self, data: bytes) -> bool:
        sock = self._sock
        if sock is None:
            return False
        try:
            sock.sendto(data, self.address)
        except OSError:  # BlockingIOError (full buffer), ECONNREFUSED, ENOENT: drop, never block
            return False
        return True

    def _count(self, ok: bool) -> bool:
        if ok:
            self.sent += 1
        elif self._sock is not None:
            self.dropped += 1
        return ok

    def watchdog(self) -> bool:
        """``WATCHDOG=1``: one non-blocking sendto of a prebuilt datagram. Real-time safe."""
        return self._count(self._try(self._WATCHDOG))

    def progress(self, now_ns: int) -> bool:
        """Call from the loop once per completed tick with the loop's own clock (``perf_counter_ns``).

        Sends ``WATCHDOG=1`` when ``ping_interval_s`` has passed since the last ping (the first call
        pings); otherwise returns False after one comparison. Returns True when a ping was sent.
        """
        if self._ping_ns is None or now_ns < self._next_ping_ns:
            return False
        self._next_ping_ns = now_ns + self._ping_ns
        return self.watchdog()

    def notify(self, state: str, wait_s: float = 0.0) -> bool:
        """Send ``state``. With ``wait_s > 0``, retry a full buffer for up to that long (not in the loop)."""
        data = state.encode()
        ok = self._try(data)
        deadline = time.monotonic() + wait_s
        while not ok and self._sock is not None and time.monotonic() < deadline:
            time.sleep(0.001)
            ok = self._try(data)
        return self._count(ok)

    def ready(self, status_text: str | None = None) -> bool:
        """``READY=1`` after set-up; waits up to 1 s on a full buffer."""
        return self.notify("READY=1" + (f"\nSTATUS={status_text}" if status_text else ""), wait_s=1.0)

    def stopping(self, status_text: str | None = None) -> bool:
        return self.notify("STOPPING=1" + (f"\nSTATUS={status_text}" if status_text else ""),
                           wait_s=1.0)

    def status(self, text: str) -> bool:
        """``STATUS=text``, non-blocking: fine about once a second from the loop's status output."""
        return self.notify("STATUS=" + text.replace("\n", " "))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> "Notifier":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
