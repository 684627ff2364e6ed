"""The ``/tdfh/tick`` message of a run log: its ROS 1 schema (made from the record layout), its
payload, and the one decoder of both encodings a log may hold (lifecycle side: the sidecar's logger
writes it, the log readers read it; never the 1 kHz loop).

Logs written since the binary ticks have the schema ``tdfh/Tick`` (``ros1msg``) and the message
encoding ``ros1``: the record exactly as the loop packed it into the ring (``RECORD_STRUCT``,
little-endian, no padding: the ROS 1 serialization of those fields in that order) followed by
``string state_name`` (uint32 length, then the ASCII name). Earlier logs have JSON ticks (a JSON
Schema, message encoding ``json``). Either decodes here to the same dict: every field of
``RECORD_FIELDS`` and ``state_name``, with a non-finite float as None (what JSON's null reads as).
Standard library only: ``replay --verify`` imports no numpy. docs/logging.md, "What is in a file".
"""

from __future__ import annotations

import math
import struct
from operator import itemgetter

from tdfh_rt.ipc.layout import FIELD_NAMES, RECORD_FIELDS, RECORD_FORMAT, RECORD_SIZE, RECORD_STRUCT
from tdfh_rt.states import STATE_NAMES

TICK_TOPIC = "/tdfh/tick"
SCHEMA_NAME = "tdfh/Tick"
SCHEMA_ENCODING = "ros1msg"
#: the message encodings of the ticks: written now (ros1), and in every log before them (json)
ROS1 = "ros1"
JSON = "json"
#: the ROS 1 type of each struct code of ``RECORD_FIELDS``
ROS1_TYPES = {"Q": "uint64", "d": "float64", "B": "uint8", "H": "uint16", "I": "uint32",
              "q": "int64"}
#: bytes of a payload before the state's name: the record and the name's length
FIXED = RECORD_SIZE + 4

_HEAD = struct.Struct(RECORD_FORMAT + "I")
_U32 = struct.Struct("<I")
#: a decoded tick's keys, in the order of the JSON ticks (the fields, then ``state_name``)
KEYS: tuple[str, ...] = FIELD_NAMES + ("state_name",)
_TEMPLATE = dict.fromkeys(KEYS)
_FLOATS = tuple(i for i, (_, code) in enumerate(RECORD_FIELDS) if code == "d")
#: the true plant angles: NaN on every tick on hardware (no true state), so looked at first
_TRUE = tuple(FIELD_NAMES.index(n) for n in ("theta_true", "psi_true"))
_OTHER_FLOATS = tuple(i for i in _FLOATS if i not in _TRUE)
_others = itemgetter(*_OTHER_FLOATS)


def msgdef() -> str:
    """The ``ros1msg`` text of ``tdfh/Tick``: one ``TYPE NAME`` line per field of the record, in
    its order, then ``string state_name``."""
    lines = [f"{ROS1_TYPES[code]} {name}" for name, code in RECORD_FIELDS]
    lines.append("string state_name")
    return "\n".join(lines) + "\n"


def state_name(state: int) -> str:
    """The name a tick carries for a state code (an unknown code as its number)."""
    return STATE_NAMES[state] if 0 <= state < len(STATE_NAMES) else str(state)


def name_tail(name: str) -> bytes:
    """The end of a payload: ``string state_name`` (uint32 length and the ASCII bytes)."""
    b = name.encode("ascii")
    return _U32.pack(len(b)) + b


def encode(values, name: str | None = None) -> bytes:
    """A record tuple (``FIELD_NAMES`` order) to a ``ros1`` payload; the name from its state
    unless given."""
    if name is None:
        name = state_name(values[FIELD_NAMES.index("state")])
    return RECORD_STRUCT.pack(*values) + name_tail(name)


def encode_dict(d: dict) -> bytes:
    """A decoded tick (None for a non-finite float, as the readers give it) back to a payload:
    None is written as NaN. For tools and tests that rewrite a log's ticks."""
    return encode([math.nan if d[k] is None else d[k] for k in FIELD_NAMES], d["state_name"])


class TickDecodeError(ValueError):
    """A ``/tdfh/tick`` payload that is not a tick; the message says which one and what is wrong."""


def _fault(k: int, data) -> TickDecodeError:
    """What is wrong with payload ``k`` (counted from 0 in the order given) that did not decode."""
    where = f"{TICK_TOPIC} message {k}"
    n = len(data)
    if n < FIXED:
        return TickDecodeError(f"{where}: {n} bytes, shorter than a tick ({FIXED} bytes and the "
                               "state's name)")
    length = _U32.unpack_from(data, RECORD_SIZE)[0]
    if n != FIXED + length:
        return TickDecodeError(f"{where}: its state_name length says {length} bytes, "
                               f"{n - FIXED} follow")
    return TickDecodeError(f"{where}: its state_name is not ASCII text")


def _ros1(datas, first: int = 0) -> list[dict]:
    unpack = _HEAD.unpack_from
    copy = _TEMPLATE.copy
    isfinite = math.isfinite
    names: dict[bytes, str] = {}
    out: list[dict] = []
    append = out.append
    for k, data in enumerate(datas, first):
        try:
            t = unpack(data)
        except struct.error:
            raise _fault(k, data) from None
        if len(data) != FIXED + t[-1]:
            raise _fault(k, data)
        d = copy()
        d.update(zip(KEYS, t))          # state_name gets the length here, the name just below
        tail = data[FIXED:]
        name = names.get(tail)
        if name is None:
            try:
                name = names[tail] = tail.decode("ascii")
            except UnicodeDecodeError:
                raise _fault(k, data) from None
        d["state_name"] = name
        if not isfinite(sum(t)):        # a NaN or an infinity somewhere (or a sum that overflowed)
            for i in _TRUE:
                if not isfinite(t[i]):
                    d[KEYS[i]] = None
            if not isfinite(sum(_others(t))):
                for i in _OTHER_FLOATS:
                    if not isfinite(t[i]):
                        d[KEYS[i]] = None
        append(d)
    return out


def decode(encoding: str, datas, first: int = 0) -> list[dict]:
    """The ticks of the payloads ``datas`` of one channel of message encoding ``encoding``.

    ``ros1``: a payload that is short, whose name length does not add up, or whose name is not
    ASCII raises ``TickDecodeError`` naming it (``first`` + its index). ``json``: orjson's values,
    as every reader read them before; a payload that does not decode raises orjson's
    ``JSONDecodeError`` (a ValueError). Another encoding raises ``TickDecodeError``."""
    if encoding == ROS1:
        return _ros1(datas, first)
    if encoding == JSON:
        import orjson   # lazy: a binary log never needs it
        loads = orjson.loads
        return [loads(x) for x in datas]
    raise TickDecodeError(f"{TICK_TOPIC}: message encoding {encoding!r} is not one of the tick's "
                          f"({ROS1}, {JSON})")


def decode_one(encoding: str, data) -> dict:
    """One tick (``decode`` of one payload)."""
    return decode(encoding, (data,))[0]
