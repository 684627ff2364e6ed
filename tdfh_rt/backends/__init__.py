"""Backends chosen by URL, imported only when chosen (the python-can pattern).

- ``sim://`` the in-process simulated plant; query options ``actuation=ideal|realistic``, ``seed=N``.
- ``replay://FILE`` a logged run fed back into the loop (pipeline tests).
- ``serial://DEVICE?baud=N`` the bench MCU over a serial device (``serial:///dev/ttyACM0``).
- ``can://INTERFACE/CHANNEL`` the bench MCU over CAN with python-can (``can://socketcan/can0``,
  ``can://virtual/NAME`` in one process with the HIL emulator).

An unknown scheme is refused with the list of known ones.
"""

from __future__ import annotations

import importlib
from urllib.parse import parse_qsl, urlsplit

from tdfh_rt.errors import SetupError

#: scheme -> "module:class"
BACKENDS = {
    "sim": "tdfh_rt.backends.sim:SimBackend",
    "replay": "tdfh_rt.backends.replay:ReplayBackend",
    "serial": "tdfh_rt.backends.serial:SerialBackend",
    "can": "tdfh_rt.backends.can:CanBackend",
}


class BackendURLError(SetupError, ValueError):
    """A malformed or unknown backend URL; the message says what is allowed."""

    where = "--backend"


def parse_url(url: str) -> tuple[str, str, dict[str, str]]:
    """(scheme, location, options) of a backend URL."""
    if "://" not in url:
        raise BackendURLError(f"--backend: '{url}' is not a URL (allowed: "
                              + ", ".join(f"{s}://..." for s in BACKENDS) + ")")
    parts = urlsplit(url)
    scheme = parts.scheme
    if scheme not in BACKENDS:
        raise BackendURLError(f"--backend: unknown scheme '{scheme}://' (allowed: "
                              + ", ".join(f"{s}://" for s in BACKENDS) + ")")
    location = (parts.netloc + parts.path) if parts.netloc or parts.path else ""
    try:
        opts = dict(parse_qsl(parts.query, keep_blank_values=True, strict_parsing=bool(parts.query)))
    except ValueError:
        raise BackendURLError(f"--backend: malformed query '{parts.query}' in '{url}'") from None
    return scheme, location, opts


def open_backend(url: str, cfg, scenario, **kw):
    """Create (not yet open) the backend for ``url``. Lifecycle side."""
    scheme, location, opts = parse_url(url)
    mod_name, cls_name = BACKENDS[scheme].split(":")
    cls = getattr(importlib.import_module(mod_name), cls_name)
    backend = cls.from_url(location, opts, cfg, scenario, **kw)
    backend.url = url
    return backend
