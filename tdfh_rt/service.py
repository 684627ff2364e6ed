"""Rendering ``systemd/tdfh-rt.service`` with the absolute path of the installed ``tdfh-rt``
script: only the program of its one ``ExecStart=`` line is replaced (systemd needs the real path; a
venv puts the script elsewhere). The commands ``tdfh-rt service render`` and
``python -m tdfh_rt.service render`` are ``tdfh_rt.cli.service``; docs/service.md."""

from __future__ import annotations

import importlib
import os
import re
import shutil
import sys
from pathlib import Path

from tdfh_rt.errors import SetupError

__all__ = ["RenderError", "default_template", "default_exec", "quote_exec_path", "render_unit"]

UNIT_NAME = "tdfh-rt.service"
_EXEC_RE = re.compile(r'^(ExecStart=)([-@:+!]*)("[^"\n]*"|\S+)(.*)$', re.M)


class RenderError(SetupError):
    """The unit cannot be rendered; the message says why."""


def default_template() -> Path:
    return Path(__file__).resolve().parents[1] / "systemd" / UNIT_NAME


def default_exec() -> str | None:
    """The installed ``tdfh-rt`` script: beside ``sys.executable``, in ``sys.prefix/bin``, or on $PATH."""
    for folder in (Path(sys.executable).parent, Path(sys.prefix) / "bin"):
        cand = folder / "tdfh-rt"
        if cand.is_file() and os.access(cand, os.X_OK):
            return str(cand.absolute())
    found = shutil.which("tdfh-rt")
    return str(Path(found).absolute()) if found else None


def quote_exec_path(path: str) -> str:
    """``path`` as a systemd command-line word: ``%`` and ``$`` escaped, quoted if needed."""
    if not os.path.isabs(path):
        raise RenderError(f"the program must be an absolute path, got '{path}'")
    if any(c in path for c in "\n\r\"'"):
        raise RenderError(f"the program path holds a quote or a line break: {path!r}")
    word = path.replace("\\", "\\\\").replace("%", "%%").replace("$", "$$")
    return f'"{word}"' if any(c.isspace() for c in word) else word


def render_unit(exec_path: str, template: str | None = None) -> str:
    """The unit text with ``exec_path`` as the program of its single ``ExecStart=`` line."""
    text = default_template().read_text() if template is None else template
    matches = _EXEC_RE.findall(text)
    if len(matches) != 1:
        raise RenderError(f"the template must have exactly one ExecStart= line, it has {len(matches)}")
    word = quote_exec_path(exec_path)
    # a replacement function's result is taken literally: no backslash processing
    return _EXEC_RE.sub(lambda m: m.group(1) + m.group(2) + word + m.group(4), text, count=1)


if __name__ == "__main__":
    # by name, not an import statement: run as a script this file is __main__, not tdfh_rt.service,
    # so the command module importing tdfh_rt.service is no circle
    sys.exit(importlib.import_module("tdfh_rt.cli.service").main())
