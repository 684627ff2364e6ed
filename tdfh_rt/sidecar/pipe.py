"""The pipe between the loop's process and its sidecar: whole Python objects (pickles with a length
in front) over one end of a ``socket.socketpair``. It carries only the start-up and the end of a
run: the import hints, the sidecar's configuration, "ready", "stop" and the summary. Nothing per
tick goes through it (the records and commands are in shared memory, ``tdfh_rt.ipc``).

It is what ``multiprocessing.connection.Connection`` did for these messages, without the 20 ms of
``multiprocessing`` that it imported into both processes at every start. Lifecycle side only.
"""

from __future__ import annotations

import pickle
import select
import socket
import struct

_HEAD = struct.Struct("!I")
#: a message longer than this is refused (the summary is a few kilobytes)
MAX_MESSAGE = 64 << 20


class Pipe:
    """One end of the pipe: ``send(obj)``, ``recv()`` (EOFError when the other end closed),
    ``poll(timeout)`` and ``close()``. One reader and one writer at a time. Lifecycle side."""

    def __init__(self, sock: socket.socket) -> None:
        sock.setblocking(True)
        self._sock = sock

    @classmethod
    def from_fd(cls, fd: int) -> "Pipe":
        """The end inherited as file descriptor ``fd`` (the sidecar's interpreter)."""
        return cls(socket.socket(fileno=fd))

    def fileno(self) -> int:
        return self._sock.fileno()

    def send(self, obj) -> None:
        """Send ``obj`` whole. pickle's errors (an object that cannot be sent) and OSError (the
        other end is gone) pass through."""
        data = pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL)
        if len(data) > MAX_MESSAGE:       # refused before a byte is written: the pipe stays whole
            raise OSError(f"a message of {len(data)} bytes for the sidecar's pipe (allowed: at most "
                          f"{MAX_MESSAGE})")
        self._sock.sendall(_HEAD.pack(len(data)) + data)

    def recv(self):
        """The next object; EOFError when the other end closed (also in the middle of one)."""
        (n,) = _HEAD.unpack(self._read(_HEAD.size))
        if n > MAX_MESSAGE:
            raise OSError(f"a message of {n} bytes on the sidecar's pipe (allowed: at most {MAX_MESSAGE})")
        return pickle.loads(self._read(n))

    def _read(self, n: int) -> bytes:
        buf = bytearray()
        while len(buf) < n:
            chunk = self._sock.recv(n - len(buf))
            if not chunk:
                raise EOFError("the other end of the sidecar's pipe closed")
            buf += chunk
        return bytes(buf)

    def poll(self, timeout: float | None = 0.0) -> bool:
        """True when a message (or the other end's close) is waiting, within ``timeout`` seconds
        (None: without limit; below 0: 0). OSError once this end is closed."""
        fd = self._sock.fileno()
        if fd < 0:
            raise OSError("the sidecar's pipe is closed")
        p = select.poll()
        p.register(fd, select.POLLIN)
        ms = None if timeout is None else max(0, int(timeout * 1000 + 0.999))
        return bool(p.poll(ms))

    def close(self) -> None:
        self._sock.close()
