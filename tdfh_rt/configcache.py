"""The validated configs of past runs: ``tdfh-rt run`` starts without importing pydantic.

pydantic and the config's models take about 0.2 s of every start of the daemon to import, and a
bench runs the same config again and again. ``load`` therefore keeps what ``tdfh_rt.config.load``
returned for the same inputs, in the per-user cache folder (``fileio.cache_dir()``), and reads it back
as ``ConfigView`` objects: the same fields, values and methods (``tdfh_rt.configbase``), read-only.

The key of an entry is everything the validated result depends on: the bytes of the config file, of
the scenario file and the command line's overrides, and the validating code (the bytes of
``config.py``, this module, ``configbase.py`` and the control modules its validators use) with the
installed pydantic. Change any of them and the config is validated again by pydantic, as on the
first run: a cache entry is only ever the output of that validation. A bad config is never cached,
so its errors always come from pydantic. A missing, unreadable or damaged entry (each is checked by
its digest) is validated again; a cache that cannot be written is only slower.
``TDFH_CONFIG_CACHE=0`` validates every time (docs/daemon.md, "Start-up").

Lifecycle side only: nothing here runs per tick.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
from pathlib import Path

from tdfh_rt import configbase
from tdfh_rt.fileio import cache_dir, code_stamp, json_digest, write_atomic

#: the folder of the entries in ``fileio.cache_dir()``, and how many of them are kept
FOLDER = "configs"
KEEP = 64
#: ``TDFH_CONFIG_CACHE=0`` turns the cache off
ENV = "TDFH_CONFIG_CACHE"

_HERE = Path(__file__).resolve().parent
#: the code that decides what a validated config is (``config.py`` imports the rest from these)
_CODE = ("config.py", "configbase.py", "configcache.py", "control/model.py", "control/base.py",
         "errors.py")


# ------------------------------------------------------------------------------------- the views

class ConfigView:
    """One validated config section (or the whole config, or a scenario) read back from the cache:
    the attributes, values and methods of the pydantic model it was made from, read-only.
    ``model_dump()`` gives the plain values, as the model's does."""

    _kind = "ConfigView"

    def __setattr__(self, name, value):
        raise AttributeError(f"{self._kind} is read-only (a validated config): cannot set '{name}'")

    def __delattr__(self, name):
        raise AttributeError(f"{self._kind} is read-only (a validated config): cannot delete '{name}'")

    def model_dump(self, *, mode: str = "python") -> dict:
        """The plain values (every one is a JSON value: ``mode`` changes nothing)."""
        if mode not in ("python", "json"):
            raise ValueError(f"mode {mode!r} (allowed: python, json)")
        return self._values(False)

    def _values(self, tagged: bool) -> dict:
        """The values, each section a dict; ``tagged`` puts its class name under ``@`` (``view``
        reads that back)."""
        out = {"@": self._kind} if tagged else {}
        for k, v in self.__dict__.items():
            out[k] = _values(v, tagged)
        return out

    def __eq__(self, other):
        if isinstance(other, ConfigView):
            return self._kind == other._kind and self.model_dump() == other.model_dump()
        dump = getattr(other, "model_dump", None)        # the pydantic model of the same config
        if callable(dump) and type(other).__name__ == self._kind:
            return self.model_dump() == dump()
        return NotImplemented

    def __hash__(self):
        return hash((self._kind, json.dumps(self.model_dump(), sort_keys=True)))

    def __reduce__(self):
        return (view, (self._values(True),))

    def __repr__(self):
        return f"{self._kind}({', '.join(f'{k}={v!r}' for k, v in self.__dict__.items())})"


_classes: dict[str, type] = {}


def _view_class(kind: str) -> type:
    cls = _classes.get(kind)
    if cls is None:
        methods = configbase.METHODS.get(kind)
        bases = (methods, ConfigView) if methods is not None else (ConfigView,)
        cls = _classes[kind] = type(kind, bases, {"_kind": kind, "__module__": __name__})
    return cls


def _values(v, tagged: bool):
    if isinstance(v, ConfigView):
        return v._values(tagged)
    if isinstance(v, list):
        return [_values(x, tagged) for x in v]
    return v


def view(tree: dict) -> ConfigView:
    """The ``ConfigView`` of an encoded model (``encode``)."""
    obj = object.__new__(_view_class(tree["@"]))
    d = obj.__dict__
    for k, v in tree.items():
        if k != "@":
            d[k] = _decode(v)
    return obj


def _decode(v):
    if isinstance(v, dict):
        return view(v)
    if isinstance(v, list):
        return [_decode(x) for x in v]
    return v


def encode(model) -> dict:
    """A validated pydantic model as plain JSON data with its class names (``view`` reads it back).
    Raises TypeError for a value that is not a JSON value or a model (it is then not cached)."""
    out = {"@": type(model).__name__}
    for name in type(model).model_fields:
        out[name] = _encode_value(getattr(model, name))
    return out


def _encode_value(v):
    if hasattr(type(v), "model_fields"):
        return encode(v)
    if isinstance(v, list):
        return [_encode_value(x) for x in v]
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    raise TypeError(f"a config value of type {type(v).__name__} is not cached")


# -------------------------------------------------------------------------------------- the cache

@functools.lru_cache(maxsize=1)
def _stamp() -> str:
    """The validating code and the installed pydantic (once per process: neither changes during
    it)."""
    return code_stamp([_HERE / rel for rel in _CODE], ["pydantic", "pydantic_core"])


def _file_bytes(path) -> bytes | None:
    """The bytes of a regular file, else None (a missing or odd file is left to the validation,
    which names what is wrong)."""
    try:
        p = Path(path)
        if not p.is_file():
            return None
        return p.read_bytes()
    except (OSError, ValueError):
        return None


def key(config_file: str | None, scenario: str, cli_overrides: dict | None) -> str | None:
    """The key of these inputs, or None when they cannot be cached (a file that is not a regular
    file, an unknown scenario: the validation reports it)."""
    try:
        scen_path = configbase.scenario_path(scenario)
    except Exception:      # an unknown scenario name: config.load names it
        return None
    scen = _file_bytes(scen_path)
    conf = _file_bytes(config_file) if config_file is not None else b""
    if scen is None or conf is None:
        return None
    try:
        over = json.dumps(cli_overrides or {}, sort_keys=True, allow_nan=False)
        stamp = _stamp()
    except (OSError, TypeError, ValueError):
        return None
    h = hashlib.sha256()
    for part in (stamp, "config" if config_file is not None else "no config", conf, "scenario", scen,
                 "overrides", over):
        h.update(part if isinstance(part, bytes) else part.encode())
        h.update(b"\0")
    return h.hexdigest()[:40]


def _read(k: str):
    try:
        data = json.loads((cache_dir() / FOLDER / f"{k}.json").read_text(encoding="utf-8"))
        body = {"config": data["config"], "scenario": data["scenario"]}
        if data["key"] != k or data["sha"] != json_digest(k, body):
            return None
        cfg, scen = view(body["config"]), view(body["scenario"])
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None
    if cfg._kind != "Config" or scen._kind != "ScenarioConfig":
        return None
    return cfg, scen


def _write(k: str, body: dict) -> None:
    folder = cache_dir() / FOLDER
    try:
        folder.mkdir(parents=True, exist_ok=True)
        write_atomic(folder / f"{k}.json", json.dumps({"key": k, "sha": json_digest(k, body), **body},
                                                       allow_nan=False))
        old = sorted(folder.glob("*.json"), key=lambda p: p.stat().st_mtime)[:-KEEP]
        for p in old:
            p.unlink()
    except (OSError, ValueError):
        pass


def enabled() -> bool:
    return os.environ.get(ENV, "1").strip().lower() not in ("0", "off", "no", "false")


def load(config_file: str | None = None, scenario: str = "paper",
         cli_overrides: dict | None = None):
    """``tdfh_rt.config.load`` through the cache: (config, scenario) as ``ConfigView`` objects.
    Bad input raises ``ConfigError`` from the validation, as ``config.load`` does."""
    k = key(config_file, scenario, cli_overrides) if enabled() else None
    if k is not None:
        got = _read(k)
        if got is not None:
            return got
    from tdfh_rt import config  # lazy: pydantic, only when these inputs were not validated before
    cfg, scen = config.load(config_file, scenario, cli_overrides)
    try:
        body = {"config": encode(cfg), "scenario": encode(scen)}
    except TypeError:
        return cfg, scen
    # the inputs read again: a file changed during the validation is not cached under the old key
    if k is not None and key(config_file, scenario, cli_overrides) == k:
        _write(k, body)
    return view(body["config"]), view(body["scenario"])
