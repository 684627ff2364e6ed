"""Fault injection of the HIL emulator: rates (flags) and timed faults (flags or a schedule file).

Takes ``--drop``/``--bitflip``/``--garbage`` rates and ``KIND@T[:ARG]`` faults (``--fault`` or a TOML
``--schedule`` of ``[[fault]]`` tables with ``kind``, ``at``, ``arg``), timed from ``--fault-clock``
(``arm`` or ``start``); gives the emulator what to do to each frame and tick. The kinds, their
arguments and the daemon's tested reactions are in docs/hil.md (section "Fault injection").
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field

KINDS = ("stall", "disconnect", "freeze", "garbage", "envelope", "servo-stuck", "estop", "enc-fault",
         "drop", "bitflip", "reset", "reset-zero", "reset-silent")
RESETS = ("reset", "reset-zero", "reset-silent")
NEEDS_ARG = {"stall", "disconnect", "garbage", "drop", "bitflip"}
PROBABILITY = {"drop", "bitflip"}


class FaultSpecError(ValueError):
    """A malformed fault; the message says what is allowed."""


@dataclass
class Fault:
    kind: str
    at: float
    arg: float | None = None
    # filled in by the emulator
    injected_s: float | None = None
    injected_ns: int = 0
    ended_s: float | None = None
    zero_command_ms: float | None = None
    outputs_zero_ms: float | None = None
    notes: dict = field(default_factory=dict)

    def report(self) -> dict:
        def r(x):
            return None if x is None else round(x, 3)
        return {"kind": self.kind, "at": self.at, "arg": self.arg, "injected_s": r(self.injected_s),
                "ended_s": r(self.ended_s), "zero_command_ms": r(self.zero_command_ms),
                "outputs_zero_ms": r(self.outputs_zero_ms), **self.notes}


def _check(kind: str, at: float, arg, where: str) -> Fault:
    allowed = f"allowed kinds: {', '.join(KINDS)}"
    if kind not in KINDS:
        raise FaultSpecError(f"{where}: unknown fault '{kind}' ({allowed})")
    if not (isinstance(at, (int, float)) and 0.0 <= at < 1e6):
        raise FaultSpecError(f"{where}: time '{at}' (allowed: seconds, 0 <= T < 1e6)")
    if arg is None and kind in NEEDS_ARG:
        raise FaultSpecError(f"{where}: '{kind}' needs an argument ({kind}@T:ARG, see python -m hil "
                             "serial --help)")
    if arg is not None and kind in RESETS:
        raise FaultSpecError(f"{where}: '{kind}' takes no argument ({kind}@T)")
    if arg is not None:
        if not isinstance(arg, (int, float)) or isinstance(arg, bool):
            raise FaultSpecError(f"{where}: argument '{arg}' of '{kind}' is not a number")
        if kind in PROBABILITY and not 0.0 <= arg <= 1.0:
            raise FaultSpecError(f"{where}: '{kind}' probability {arg} (allowed: 0 to 1)")
        if kind not in PROBABILITY and not 0 < arg <= 3.6e6:
            raise FaultSpecError(f"{where}: '{kind}' argument {arg} (allowed: 0 < ARG <= 3600000)")
    return Fault(kind, float(at), None if arg is None else float(arg))


def parse_flag(spec: str) -> Fault:
    """``KIND@T[:ARG]``."""
    kind, sep, rest = spec.partition("@")
    if not sep:
        raise FaultSpecError(f"--fault '{spec}' (allowed: KIND@SECONDS[:ARG], e.g. stall@3:40)")
    at_s, _, arg_s = rest.partition(":")
    try:
        at = float(at_s)
        arg = float(arg_s) if arg_s else None
    except ValueError:
        raise FaultSpecError(f"--fault '{spec}': T and ARG must be numbers (e.g. stall@3:40)") from None
    return _check(kind, at, arg, f"--fault '{spec}'")


def load_schedule(path: str) -> list[Fault]:
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except FileNotFoundError:
        raise FaultSpecError(f"--schedule: {path}: no such file") from None
    except IsADirectoryError:
        raise FaultSpecError(f"--schedule: '{path}' is a folder, not a file") from None
    except tomllib.TOMLDecodeError as e:
        raise FaultSpecError(f"--schedule: {path}: TOML syntax error: {e}") from None
    except OSError as e:
        raise FaultSpecError(f"--schedule: {path}: {e.strerror}") from None
    extra = set(data) - {"fault"}
    if extra:
        raise FaultSpecError(f"--schedule: {path}: unknown table(s) {sorted(extra)} (allowed: [[fault]])")
    out = []
    for i, item in enumerate(data.get("fault", [])):
        where = f"--schedule: {path}: fault[{i}]"
        if not isinstance(item, dict):
            raise FaultSpecError(f"{where}: must be a table")
        bad = set(item) - {"kind", "at", "arg"}
        if bad:
            raise FaultSpecError(f"{where}: unknown key(s) {sorted(bad)} (allowed: kind, at, arg)")
        if "kind" not in item or "at" not in item:
            raise FaultSpecError(f"{where}: needs kind and at")
        out.append(_check(item["kind"], item["at"], item.get("arg"), where))
    return out
