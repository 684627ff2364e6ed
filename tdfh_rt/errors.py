"""The project's error base and every exit code of ``tdfh-rt`` (a leaf: standard library only, so
the command line can catch them before it knows which command runs). A ``TdfhError`` carries the
exit code of the process it ends; a ``SetupError`` is bad input or a refused start (a flag, a config
key, a file, a backend URL, a device, real-time setup, the sidecar) and names ``where``; the command
line prints ``tdfh-rt: error: <where>: <message>`` and exits with the code (docs/daemon.md)."""

from __future__ import annotations

EXIT_OK = 0
EXIT_INTERNAL = 1        # an internal error (a bug): the only failure without a stated cause
EXIT_USAGE = 2           # bad input, or a start refused before the first tick
EXIT_FAILSAFE = 3        # run: the run ended in FAILSAFE
EXIT_REFUSED = 4         # ctl: the daemon refused the request (the reason goes to stderr)
EXIT_FAILED = 5          # calibrate/check: a procedure was aborted or a check failed; tune: no design
EXIT_INTERRUPTED = 130   # Ctrl-C


class TdfhError(Exception):
    """The base of the project's errors: ``exit_code`` is that of the process it ends, ``where``
    (optional) the flag or config key it is about."""

    exit_code = EXIT_INTERNAL
    where: str | None = None

    def __init__(self, message: str = "", *, where: str | None = None) -> None:
        super().__init__(message)
        if where is not None:
            self.where = where

    def lines(self) -> list[str]:
        """The message for a person, one problem a line, each prefixed with ``where`` unless the
        line names it already."""
        text = str(self)
        out = []
        for line in (text.splitlines() or [""]):
            if self.where and not line.startswith(f"{self.where}:"):
                line = f"{self.where}: {line}"
            out.append(line)
        return out


class SetupError(TdfhError):
    """Bad input or a refused start: a flag, a config key, an argument, a file, a device."""

    exit_code = EXIT_USAGE


class UsageError(SetupError):
    """Bad command-line input; the message names the argument and what is allowed."""


class ConfigError(SetupError):
    """A config, scenario or argument that failed validation. ``errors`` is a list of messages."""

    def __init__(self, errors: list[str], *, where: str | None = None) -> None:
        super().__init__("\n".join(errors), where=where)
        self.errors = errors

