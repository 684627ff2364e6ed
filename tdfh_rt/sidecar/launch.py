"""Starting the sidecar's interpreter ahead of its configuration (``launch``, ``prelaunch_for``).

This module imports only what a ``Popen`` needs, so that ``tdfh-rt run`` can start the sidecar's
interpreter before it even imports the rest of the daemon (docs/daemon.md, "Start-up"). The
sidecar itself is in ``tdfh_rt.sidecar.process``. Lifecycle side only.
"""

from __future__ import annotations

import json
import socket
import subprocess
import sys

from tdfh_rt.errors import SetupError

#: the sidecar interpreter's first lines (``python -c``): ignore Ctrl-C (the loop handles it), take
#: the parent's ``sys.path`` from the command line, then import only ``tdfh_rt.sidecar.process``,
#: which waits on the pipe for its hints and its configuration
_BOOT = ("import json, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
         "sys.path[:] = json.loads(sys.argv[2]); "
         "from tdfh_rt.sidecar.pipe import Pipe; conn = Pipe.from_fd(int(sys.argv[1])); "
         "from tdfh_rt.sidecar.process import _launched_main; _launched_main(conn)")


def _interpreter_flags() -> list:
    """The flags of this interpreter that a child should get too (-X, -W, -I...)."""
    flags = getattr(subprocess, "_args_from_interpreter_flags", None)
    try:
        return list(flags()) if flags else []
    except Exception:
        return []


class SidecarError(SetupError):
    """The sidecar could not start (bad consumer, socket in use, ring missing) or did not answer."""


class Launch:
    """A sidecar interpreter started ahead of its configuration (``launch``). Lifecycle side.

    A new interpreter takes a few hundred milliseconds to import what the sidecar runs; started
    first, it does that on the other core while the loop's process reads its config, so
    ``Sidecar.start`` finds it ready. ``discard`` ends it (a refused start); a launch that is never
    used ends by itself when its pipe closes, and when this process dies.
    """

    def __init__(self, warm=()) -> None:
        """``warm=None`` sends no hints yet: ``warm`` sends them later (``prelaunch_for``)."""
        parent, child = socket.socketpair()
        try:
            self.proc = subprocess.Popen(
                [sys.executable, *_interpreter_flags(), "-c", _BOOT, str(child.fileno()),
                 json.dumps(list(sys.path))],
                pass_fds=(child.fileno(),), stdin=subprocess.DEVNULL)
        except OSError as e:
            parent.close()
            raise SidecarError(f"the sidecar could not start: {e.strerror or e}") from None
        finally:
            child.close()
        self._sock = parent
        self._conn = None
        self.taken = False
        self.warmed = False
        if warm is not None:
            self.warm(warm)

    @property
    def conn(self):
        """The ``tdfh_rt.sidecar.pipe.Pipe`` to the interpreter (made on first use)."""
        if self._conn is None:
            from tdfh_rt.sidecar.pipe import Pipe  # lazy: kept off the first Popen
            self._conn = Pipe(self._sock)
        return self._conn

    def warm(self, modules) -> None:
        """Send the hints of what to import (once: the interpreter waits for them before it waits
        for its configuration)."""
        if self.warmed:
            return
        self.warmed = True
        try:
            self.conn.send([str(m) for m in modules])
        except OSError:
            pass   # it died already: ``Sidecar.start`` reports it

    def discard(self) -> None:
        """End an interpreter that was not taken by a ``Sidecar`` (it holds nothing yet: no
        socket, no file, no shared memory). Safe to call twice."""
        if self.taken:
            return
        self.taken = True
        try:
            self.proc.kill()
        except OSError:
            pass
        self.proc.wait()
        try:
            (self._conn if self._conn is not None else self._sock).close()
        except OSError:
            pass


_prelaunched: Launch | None = None


def prelaunch_for(args) -> Launch | None:
    """Start a sidecar interpreter before even the command line is parsed, when ``args`` (the
    command line, without the program) are those of ``tdfh-rt run`` other than its ``--help``;
    once per process (the one started already, if any). The next ``launch`` takes it and sends its
    hints; the caller ``discard``s it when the command ends (a no-op once a ``Sidecar`` took it).
    None for another command, or when the interpreter cannot start (the run's own ``launch`` tries
    again and reports it). Lifecycle side."""
    global _prelaunched
    if _prelaunched is not None:
        return _prelaunched
    if list(args[:1]) != ["run"] or {"-h", "--help"} & set(args):
        return None
    try:
        _prelaunched = Launch(warm=None)
    except SidecarError:
        return None
    return _prelaunched


def launch(warm=()) -> Launch:
    """Start a sidecar interpreter now (or take the one of ``prelaunch_for``) and let it import
    ``warm`` (module names: hints) until a ``Sidecar(..., launched=...)`` configures it.
    Lifecycle side."""
    global _prelaunched
    got, _prelaunched = _prelaunched, None
    if got is None or got.taken or got.warmed or got.proc.poll() is not None:
        if got is not None:
            got.discard()
        return Launch(warm)
    got.warm(warm)
    return got
