"""The bench wire protocol, version 1: message layouts, COBS framing, CRC-32C, the CAN split.

One codec for the daemon's backends, the HIL emulator, the tests and the vector generator; the C
side (``firmware/tdfh_proto.c``) implements the same layouts and is checked against the same test
vectors (``vectors.txt``). ``PROTOCOL.md`` is the specification; this module follows it.

Serial frame on the wire::

    COBS( payload | CRC-32C(payload) as u32 little-endian ) | 0x00

``payload`` starts with a type byte; every type has one fixed length. All integers are little-endian.

Real-time side: ``crc32c``, ``cobs_encode``, ``cobs_decode``, the ``encode_*`` functions the
emulator calls per tick, ``CommandEncoder`` (the daemon's 1 kHz command, into buffers allocated
once), ``Decoder.feed`` and the CAN functions (``can_sensor``, ``can_command``, ``pair_check``,
``payload_of_can``). They are scalar code on preallocated tables and structs: no logging, no
exceptions out of the decoder, no per-call dictionaries. Everything else here (``decode_frame``, ``describe``) is for tests and tools.
"""

from __future__ import annotations

import struct

PROTOCOL_VERSION = 1
#: version of the reference firmware (C) and of the HIL emulator that impersonates it
FW_VERSION = (1, 0)

# ------------------------------------------------------------------------------- message types
SENSOR = 0x01      # MCU -> host, 1 kHz
COMMAND = 0x02     # host -> MCU, 1 kHz (one per sensor frame)
STATUS = 0x03      # MCU -> host, 10 Hz heartbeat
HELLO = 0x04       # MCU -> host, the answer to HELLO_REQ (and once at boot)
HELLO_REQ = 0x05   # host -> MCU, at open
CALIB = 0x06       # host -> MCU, ESC-calibration mode (enter / confirm / pulse / exit)
CALIB_ACK = 0x07   # MCU -> host, the answer to every CALIB

TYPE_NAMES = {SENSOR: "SENSOR", COMMAND: "COMMAND", STATUS: "STATUS", HELLO: "HELLO",
              HELLO_REQ: "HELLO_REQ", CALIB: "CALIB", CALIB_ACK: "CALIB_ACK"}

#: payload length (type byte included) of every type
PAYLOAD_LEN = {SENSOR: 16, COMMAND: 9, STATUS: 9, HELLO: 9, HELLO_REQ: 2, CALIB: 9, CALIB_ACK: 9}
CRC_LEN = 4
#: bytes on the wire per type, delimiter excluded (COBS adds exactly one byte below 254)
WIRE_LEN = {t: n + CRC_LEN + 1 for t, n in PAYLOAD_LEN.items()}
#: bytes on the wire per type, delimiter included
FRAME_LEN = {t: n + 1 for t, n in WIRE_LEN.items()}
MAX_WIRE = max(WIRE_LEN.values())
_WIRE_LENGTHS = tuple(sorted(set(WIRE_LEN.values()), reverse=True))
#: wire length (delimiter excluded) -> the types of that length
_TYPES_OF_WIRE = {}
for _t, _n in WIRE_LEN.items():
    _TYPES_OF_WIRE.setdefault(_n, []).append(_t)
_LEN_OF_TYPE = bytes(PAYLOAD_LEN.get(t, 0) for t in range(256))   # 0: unknown type
_IS_WIRE_LEN = bytes(1 if n in _TYPES_OF_WIRE else 0 for n in range(MAX_WIRE + 1))

# ------------------------------------------------------------------------------- flags and limits
# SENSOR flags byte
F_ENC_FAULT = 0x01   # the encoder reading is not trustworthy (the sample is invalid)
F_ESTOP = 0x02       # e-stop input open, or opened and not yet acknowledged by a disarmed command
F_WATCHDOG = 0x04    # the command watchdog tripped while armed (latched until a disarmed command)
F_ARMED = 0x08       # the ESC outputs follow the commands
F_CALIB = 0x10       # ESC-calibration mode
F_LINK = 0x20        # a valid command arrived within the watchdog time
F_ARM_REFUSED = 0x40  # armed commands are refused until a disarmed command arrives
F_BOOT = 0x80        # no disarmed command since the MCU booted: armed commands are refused
SENSOR_FLAG_NAMES = {F_ENC_FAULT: "enc_fault", F_ESTOP: "estop", F_WATCHDOG: "watchdog",
                     F_ARMED: "armed", F_CALIB: "calib", F_LINK: "link", F_ARM_REFUSED: "arm_refused",
                     F_BOOT: "boot"}

# COMMAND: the last u16 holds the servo pulse (bits 0-11) and the flags (bits 12-15)
CMD_SERVO_MASK = 0x0FFF
CMD_ARMED = 0x1000
CMD_RESERVED = 0xE000   # must be zero; the MCU rejects a command with any of them set

# STATUS state byte
S_WATCHDOG = 0x01     # watchdog latched
S_ESTOP_INPUT = 0x02  # the e-stop input is open right now
S_ESTOP_LATCH = 0x04  # e-stop latched
S_ARMED = 0x08
S_CALIB = 0x10
S_LINK = 0x20
S_ENC_FAULT = 0x40

ESC_ZERO_US = 800
ESC_MAX_US = 2000
SERVO_MIN_US = 500
SERVO_MAX_US = 2500

# CALIB operations and results
CAL_ENTER, CAL_CONFIRM, CAL_PULSE, CAL_EXIT = 1, 2, 3, 4
CAL_MAGIC = 0x424C4143  # b"CALB" little-endian
CAL_OK, CAL_REFUSED_ARMED, CAL_REFUSED_ESTOP, CAL_BAD_MAGIC, CAL_BAD_TOKEN, CAL_NOT_ACTIVE, \
    CAL_BAD_PULSE, CAL_BAD_OP = range(8)
CAL_OFF, CAL_PENDING, CAL_ACTIVE = 0, 1, 2
CAL_CONFIRM_MS = 1000   # the confirmation must follow the ENTER within this time

# ------------------------------------------------------------------------------- CAN (classic, 8 bytes)
CAN_CMD = 0x100
CAN_COUNTS = 0x110
CAN_META = 0x111
CAN_STATUS = 0x120
CAN_HELLO = 0x130
CAN_HELLO_REQ = 0x140
CAN_CALIB = 0x150
CAN_CALIB_ACK = 0x151
CAN_FROM_MCU = (CAN_COUNTS, CAN_META, CAN_STATUS, CAN_HELLO, CAN_CALIB_ACK)
CAN_TO_MCU = (CAN_CMD, CAN_HELLO_REQ, CAN_CALIB)
CAN_DLC = {CAN_CMD: 8, CAN_COUNTS: 8, CAN_META: 8, CAN_STATUS: 8, CAN_HELLO: 8, CAN_HELLO_REQ: 1,
           CAN_CALIB: 8, CAN_CALIB_ACK: 8}
#: serial type <-> CAN identifier, for the messages that map one to one (data = payload[1:])
CAN_ID_OF_TYPE = {COMMAND: CAN_CMD, STATUS: CAN_STATUS, HELLO: CAN_HELLO, HELLO_REQ: CAN_HELLO_REQ,
                  CALIB: CAN_CALIB, CALIB_ACK: CAN_CALIB_ACK}
TYPE_OF_CAN_ID = {v: k for k, v in CAN_ID_OF_TYPE.items()}

# ------------------------------------------------------------------------------- structs
SENSOR_S = struct.Struct("<BBHIii")      # type, flags, seq, t_us, pitch, yaw
COMMAND_S = struct.Struct("<BHHHH")      # type, seq, mr, tr, servo | flags << 12
STATUS_S = struct.Struct("<BBBBBHH")     # type, fw_major, fw_minor, state, wd_trips, rx_bad, rx_ok
HELLO_S = struct.Struct("<BBBHBHB")      # type, proto, wd_ms, pitch_cpr (u24 as u16+u8), yaw_cpr (ditto)
HELLO_REQ_S = struct.Struct("<BB")       # type, proto
CALIB_S = struct.Struct("<BBI3x")        # type, op, arg (magic / token / mr | tr << 16)
CALIB_ACK_S = struct.Struct("<BBBBxI")   # type, op, result, state, token
CRC_S = struct.Struct("<I")
COUNTS_S = struct.Struct("<ii")          # CAN 0x110: pitch, yaw
META_S = struct.Struct("<HIBB")          # CAN 0x111: seq, t_us, flags, pair check

# ------------------------------------------------------------------------------- CRC-32C
_POLY = 0x82F63B78   # Castagnoli, reflected


def _tables():
    t0 = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ _POLY if c & 1 else c >> 1
        t0.append(c)
    t = [t0]
    for _ in range(3):
        prev = t[-1]
        t.append([(prev[i] >> 8) ^ t0[prev[i] & 0xFF] for i in range(256)])
    return tuple(tuple(x) for x in t)


_T0, _T1, _T2, _T3 = _tables()
CRC_TABLE = _T0


def _crc32c_any(data, crc: int = 0) -> int:
    """CRC-32C of any length: slicing by four over whole words, then bytes."""
    c = crc ^ 0xFFFFFFFF
    n = len(data)
    w = n >> 2
    t0, t1, t2, t3 = _T0, _T1, _T2, _T3
    if w:
        for x in struct.unpack_from("<%dI" % w, data):
            c ^= x
            c = t3[c & 0xFF] ^ t2[(c >> 8) & 0xFF] ^ t1[(c >> 16) & 0xFF] ^ t0[c >> 24]
    for i in range(w << 2, n):
        c = t0[(c ^ data[i]) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def _fixed_length_crc(n: int):
    """An unrolled CRC-32C for messages of exactly ``n`` bytes.

    For a fixed length the CRC is affine in the message bits: crc(m) = K ^ T_0[m_0] ^ ... ^
    T_{n-1}[m_{n-1}], with K the CRC of n zero bytes and T_p[v] the (linear) contribution of byte
    value v at position p. The function is one expression of n table look-ups, about 3x faster in
    CPython than the slicing-by-four loop. Built once at import, for the lengths the protocol uses.
    """
    tabs = [None] * n
    last = _T0
    tabs[n - 1] = last
    for p in range(n - 2, -1, -1):
        last = tuple(_T0[r & 0xFF] ^ (r >> 8) for r in last)
        tabs[p] = last
    ns = {f"t{i}": tabs[i] for i in range(n)}
    ns["K"] = _crc32c_any(bytes(n))
    names = ", ".join(f"b{i}" for i in range(n))
    expr = " ^ ".join(f"t{i}[b{i}]" for i in range(n))
    exec(f"def crc(data):\n    'Real-time side.'\n    {names}, = data\n    return K ^ {expr}\n", ns)  # noqa: S102
    return ns["crc"]


#: payload lengths, payload + CRC lengths, and the 15 bytes of the CAN pair check
_FIXED = {n: _fixed_length_crc(n) for n in (2, 6, 9, 13, 15, 16, 20)}
#: CRC-32C of (message + its CRC as u32 little-endian), for any message: the receiver's check
CRC_RESIDUE = 0x48674BC7


def crc32c(data, crc: int = 0) -> int:
    """CRC-32C (Castagnoli: poly 0x1EDC6F41 reflected, init and xorout 0xFFFFFFFF) of ``data``;
    ``crc`` continues a previous result. ``crc32c(b"123456789") == 0xE3069283``. Real-time side."""
    if crc == 0:
        f = _FIXED.get(len(data))
        if f is not None:
            return f(data)
    return _crc32c_any(data, crc)


# ------------------------------------------------------------------------------- COBS
def cobs_encode(data) -> bytearray:
    """COBS of ``data`` (shorter than 254 bytes, so no block reaches 254) followed by the 0x00
    delimiter. Real-time side."""
    out = bytearray()
    for part in data.split(b"\0"):
        out.append(len(part) + 1)
        out += part
    out.append(0)
    return out


def cobs_decode(src):
    """Inverse of ``cobs_encode`` for one frame without its delimiter (shorter than 255 bytes).

    Returns the decoded bytes, or None when the frame is not valid COBS (a zero byte, a code that
    points past the end, or an empty frame). Real-time side.
    """
    n = len(src)
    if n == 0 or 0 in src:
        return None
    out = bytearray(src)
    i = 0
    while True:
        code = src[i]
        if code == 0:
            return None
        i += code
        if i >= n:
            if i == n:
                del out[0]
                return out
            return None
        out[i] = 0


# ------------------------------------------------------------------------------- encoders
def frame(payload) -> bytearray:
    """A complete serial frame for ``payload``: CRC appended, COBS, delimiter. Real-time side."""
    return cobs_encode(bytes(payload) + CRC_S.pack(crc32c(payload)))


def encode_sensor(seq: int, t_us: int, pitch: int, yaw: int, flags: int) -> bytearray:
    """SENSOR frame. seq wraps at 2^16, t_us at 2^32, counts at int32. Real-time side (emulator)."""
    p = SENSOR_S.pack(SENSOR, flags & 0xFF, seq & 0xFFFF, t_us & 0xFFFFFFFF,
                      ((pitch + 0x80000000) & 0xFFFFFFFF) - 0x80000000,
                      ((yaw + 0x80000000) & 0xFFFFFFFF) - 0x80000000)
    return cobs_encode(p + CRC_S.pack(crc32c(p)))


def command_word(servo_us: int, armed: bool) -> int:
    """The last u16 of a command: servo pulse (bits 0-11, clamped to 0..4095) and the armed bit."""
    if servo_us < 0:
        servo_us = 0
    elif servo_us > CMD_SERVO_MASK:
        servo_us = CMD_SERVO_MASK
    return servo_us | (CMD_ARMED if armed else 0)


def encode_command(seq: int, mr_us: int, tr_us: int, servo_us: int, armed: bool) -> bytearray:
    """COMMAND frame. Pulses in whole microseconds (0..65535; the MCU accepts 800-2000 for the ESCs
    and 500-2500 for the servo). Real-time side (daemon)."""
    if servo_us < 0:
        servo_us = 0
    elif servo_us > CMD_SERVO_MASK:
        servo_us = CMD_SERVO_MASK
    p = COMMAND_S.pack(COMMAND, seq & 0xFFFF, mr_us & 0xFFFF, tr_us & 0xFFFF,
                       servo_us | (CMD_ARMED if armed else 0))
    return cobs_encode(p + CRC_S.pack(crc32c(p)))


class CommandEncoder:
    """COMMAND frames (serial) and CAN 0x100 data written into buffers allocated once, for the
    daemon's 1 kHz write: ``frame`` and ``can_data`` are the same bytearrays on every call and hold
    exactly what ``encode_command`` and ``can_command`` return. Real-time side (daemon)."""

    __slots__ = ("_payload", "_raw", "frame", "can_data", "_crc")

    _RAW = struct.Struct("<BHHHHI")      # the payload and its CRC, one pack
    _CAN = struct.Struct("<HHHH")

    def __init__(self) -> None:
        self._payload = bytearray(COMMAND_S.size)
        self._raw = bytearray(self._RAW.size)
        #: the serial frame: COBS adds one code byte to a block shorter than 254, then the delimiter
        self.frame = bytearray(self._RAW.size + 2)
        self.can_data = bytearray(self._CAN.size)
        self._crc = _FIXED[COMMAND_S.size]

    def encode(self, seq: int, mr_us: int, tr_us: int, servo_us: int, armed: bool) -> bytearray:
        """The serial COMMAND frame, in ``frame``. Real-time side: packs into the buffers and COBS
        encodes in place, no new container."""
        if servo_us < 0:
            servo_us = 0
        elif servo_us > CMD_SERVO_MASK:
            servo_us = CMD_SERVO_MASK
        word = servo_us | (CMD_ARMED if armed else 0)
        seq &= 0xFFFF
        mr_us &= 0xFFFF
        tr_us &= 0xFFFF
        COMMAND_S.pack_into(self._payload, 0, COMMAND, seq, mr_us, tr_us, word)
        self._RAW.pack_into(self._raw, 0, COMMAND, seq, mr_us, tr_us, word, self._crc(self._payload))
        out = self.frame
        at = 0          # where the code byte of the current block goes
        code = 1
        j = 1
        for b in self._raw:
            if b == 0:
                out[at] = code
                at = j
                code = 1
            else:
                out[j] = b
                code += 1
            j += 1
        out[at] = code
        out[j] = 0
        return out

    def encode_can(self, seq: int, mr_us: int, tr_us: int, servo_us: int, armed: bool) -> bytearray:
        """The CAN 0x100 data, in ``can_data``. Real-time side."""
        if servo_us < 0:
            servo_us = 0
        elif servo_us > CMD_SERVO_MASK:
            servo_us = CMD_SERVO_MASK
        self._CAN.pack_into(self.can_data, 0, seq & 0xFFFF, mr_us & 0xFFFF, tr_us & 0xFFFF,
                            servo_us | (CMD_ARMED if armed else 0))
        return self.can_data


def status_payload(fw_major: int, fw_minor: int, state: int, wd_trips: int, rx_bad: int,
                   rx_ok: int) -> bytes:
    return STATUS_S.pack(STATUS, fw_major & 0xFF, fw_minor & 0xFF, state & 0xFF, wd_trips & 0xFF,
                         rx_bad & 0xFFFF, rx_ok & 0xFFFF)


def hello_payload(proto: int, wd_ms: int, pitch_cpr: int, yaw_cpr: int) -> bytes:
    return HELLO_S.pack(HELLO, proto & 0xFF, wd_ms & 0xFF, pitch_cpr & 0xFFFF, (pitch_cpr >> 16) & 0xFF,
                        yaw_cpr & 0xFFFF, (yaw_cpr >> 16) & 0xFF)


def hello_req_payload(proto: int = PROTOCOL_VERSION) -> bytes:
    return HELLO_REQ_S.pack(HELLO_REQ, proto & 0xFF)


def calib_payload(op: int, arg: int = 0) -> bytes:
    """CALIB: ENTER (arg = CAL_MAGIC), CONFIRM (arg = the token), PULSE (arg = mr | tr << 16), EXIT."""
    return CALIB_S.pack(CALIB, op & 0xFF, arg & 0xFFFFFFFF)


def calib_pulse_arg(mr_us: int, tr_us: int) -> int:
    return (mr_us & 0xFFFF) | ((tr_us & 0xFFFF) << 16)


def calib_ack_payload(op: int, result: int, state: int, token: int) -> bytes:
    return CALIB_ACK_S.pack(CALIB_ACK, op & 0xFF, result & 0xFF, state & 0xFF, token & 0xFFFFFFFF)


def encode_status(*a) -> bytearray:
    return frame(status_payload(*a))


def encode_hello(*a) -> bytearray:
    return frame(hello_payload(*a))


def encode_hello_req(proto: int = PROTOCOL_VERSION) -> bytearray:
    return frame(hello_req_payload(proto))


def encode_calib(op: int, arg: int = 0) -> bytearray:
    return frame(calib_payload(op, arg))


def encode_calib_ack(*a) -> bytearray:
    return frame(calib_ack_payload(*a))


# ------------------------------------------------------------------------------- decoding
BAD_COBS, BAD_LENGTH, BAD_TYPE, BAD_CRC = "cobs", "length", "type", "crc"


def check_frame(wire):
    """Decode one frame (delimiter excluded): the payload (type byte first, CRC removed), or the
    reason it is refused (one of BAD_COBS, BAD_LENGTH, BAD_TYPE, BAD_CRC) as a str. Real-time side."""
    n = len(wire)
    if n > MAX_WIRE or not _IS_WIRE_LEN[n]:
        return BAD_LENGTH
    d = cobs_decode(wire)
    if d is None:
        return BAD_COBS
    m = n - 1 - CRC_LEN
    if _LEN_OF_TYPE[d[0]] != m:
        return BAD_TYPE if _LEN_OF_TYPE[d[0]] == 0 else BAD_LENGTH
    if crc32c(d) != CRC_RESIDUE:
        return BAD_CRC
    del d[m:]
    return d


class Decoder:
    """Streaming decoder of a byte stream of COBS frames. ``feed`` never raises.

    ``handlers`` maps a message type to a function of the payload (a bytearray, type byte first). A
    frame is accepted only when it is valid COBS, its length is the one of its type, and its CRC-32C
    matches. Resynchronization: the stream is cut at every 0x00; at most ``MAX_WIRE`` bytes are kept
    while waiting for a delimiter (anything older can no longer end a frame and is counted as
    garbage); a candidate that fails its checks is searched for a valid frame at its tail (garbage
    glued in front of a frame costs the garbage, not the frame).

    Counters: ``frames`` (accepted), ``by_type``, ``bad`` (candidates refused) and per reason
    ``bad_cobs``, ``bad_length``, ``bad_type``, ``bad_crc``; ``discarded`` (bytes thrown away),
    ``salvaged`` (frames found at the tail of a bad candidate), ``unhandled`` (valid frames of a type
    without a handler), and ``bad_streak`` (refused candidates since the last accepted frame).
    """

    __slots__ = ("handlers", "_buf", "frames", "by_type", "bad", "bad_cobs", "bad_length", "bad_type",
                 "bad_crc", "discarded", "salvaged", "unhandled", "bad_streak", "_h")

    def __init__(self, handlers: dict | None = None) -> None:
        self.handlers = dict(handlers or {})
        self._h = [None] * 256
        for t, fn in self.handlers.items():
            self._h[t] = fn
        self._buf = bytearray()
        self.frames = 0
        self.by_type = [0] * 256
        self.bad = 0
        self.bad_cobs = self.bad_length = self.bad_type = self.bad_crc = 0
        self.discarded = 0
        self.salvaged = 0
        self.unhandled = 0
        self.bad_streak = 0

    def set_handler(self, mtype: int, fn) -> None:
        """Lifecycle side."""
        self.handlers[mtype] = fn
        self._h[mtype] = fn

    def reset(self) -> None:
        """Drop a partial frame (after a reconnect). Lifecycle side."""
        self.discarded += len(self._buf)
        del self._buf[:]

    def feed(self, data) -> int:
        """Consume bytes; call the handler of every accepted frame; return the frames accepted.
        Real-time side."""
        buf = self._buf
        buf += data
        got = 0
        start = 0
        find = buf.find
        while True:
            z = find(0, start)
            if z < 0:
                break
            n = z - start
            if n > MAX_WIRE:      # only the last MAX_WIRE bytes can hold a frame
                self.discarded += n - MAX_WIRE
                start = z - MAX_WIRE
            if n:
                got += self._candidate(buf[start:z])
            start = z + 1
        if start:
            del buf[:start]
        extra = len(buf) - MAX_WIRE
        if extra > 0:
            del buf[:extra]
            self.discarded += extra
        return got

    def _accept(self, payload) -> int:
        """Count and dispatch one accepted frame. Real-time side."""
        t = payload[0]
        self.frames += 1
        self.by_type[t] += 1
        self.bad_streak = 0
        h = self._h[t]
        if h is None:
            self.unhandled += 1
        else:
            h(payload)
        return 1

    def _candidate(self, wire) -> int:
        """Check one candidate, else look for a frame at its tail. Real-time side."""
        r = check_frame(wire)
        if r.__class__ is not str:
            return self._accept(r)
        n = len(wire)
        for lw in _WIRE_LENGTHS:
            if lw < n:
                r2 = check_frame(wire[n - lw:])
                if r2.__class__ is not str:
                    self.salvaged += 1
                    self.discarded += n - lw
                    self._count_bad(r)
                    return self._accept(r2)
        self._count_bad(r)
        self.discarded += n
        return 0

    def _count_bad(self, reason: str) -> None:
        """Real-time side."""
        self.bad += 1
        self.bad_streak += 1
        if reason is BAD_CRC:
            self.bad_crc += 1
        elif reason is BAD_COBS:
            self.bad_cobs += 1
        elif reason is BAD_TYPE:
            self.bad_type += 1
        else:
            self.bad_length += 1

    def counters(self) -> dict:
        """Lifecycle side."""
        return {"frames": self.frames, "bad": self.bad, "bad_cobs": self.bad_cobs,
                "bad_length": self.bad_length, "bad_type": self.bad_type, "bad_crc": self.bad_crc,
                "discarded_bytes": self.discarded, "salvaged": self.salvaged,
                "unhandled": self.unhandled,
                "by_type": {TYPE_NAMES.get(t, str(t)): n for t, n in enumerate(self.by_type) if n}}


# ------------------------------------------------------------------------------- field views (tools, tests)
def fields(payload) -> dict:
    """The named fields of a payload (type byte first). For tests, tools and the vector file."""
    t = payload[0]
    if t == SENSOR:
        _, flags, seq, t_us, pitch, yaw = SENSOR_S.unpack(payload)
        return {"type": "SENSOR", "flags": flags, "seq": seq, "t_us": t_us, "pitch": pitch, "yaw": yaw}
    if t == COMMAND:
        _, seq, mr, tr, word = COMMAND_S.unpack(payload)
        return {"type": "COMMAND", "seq": seq, "mr": mr, "tr": tr, "servo": word & CMD_SERVO_MASK,
                "armed": int(bool(word & CMD_ARMED)), "reserved": (word & CMD_RESERVED) >> 13}
    if t == STATUS:
        _, a, b, state, wd, bad, ok = STATUS_S.unpack(payload)
        return {"type": "STATUS", "fw_major": a, "fw_minor": b, "state": state, "wd_trips": wd,
                "rx_bad": bad, "rx_ok": ok}
    if t == HELLO:
        _, proto, wd, plo, phi, ylo, yhi = HELLO_S.unpack(payload)
        return {"type": "HELLO", "proto": proto, "wd_ms": wd, "pitch_cpr": plo | phi << 16,
                "yaw_cpr": ylo | yhi << 16}
    if t == HELLO_REQ:
        return {"type": "HELLO_REQ", "proto": payload[1]}
    if t == CALIB:
        _, op, arg = CALIB_S.unpack(payload)
        return {"type": "CALIB", "op": op, "arg": arg}
    if t == CALIB_ACK:
        _, op, res, state, token = CALIB_ACK_S.unpack(payload)
        return {"type": "CALIB_ACK", "op": op, "result": res, "state": state, "token": token}
    raise ValueError(f"unknown message type 0x{t:02x}")


def payload_of(f: dict) -> bytes:
    """Inverse of ``fields``."""
    t = f["type"]
    if t == "SENSOR":
        return SENSOR_S.pack(SENSOR, f["flags"], f["seq"], f["t_us"], f["pitch"], f["yaw"])
    if t == "COMMAND":
        word = (f["servo"] & CMD_SERVO_MASK) | (CMD_ARMED if f["armed"] else 0) | (f.get("reserved", 0) << 13)
        return COMMAND_S.pack(COMMAND, f["seq"], f["mr"], f["tr"], word)
    if t == "STATUS":
        return status_payload(f["fw_major"], f["fw_minor"], f["state"], f["wd_trips"], f["rx_bad"],
                              f["rx_ok"])
    if t == "HELLO":
        return hello_payload(f["proto"], f["wd_ms"], f["pitch_cpr"], f["yaw_cpr"])
    if t == "HELLO_REQ":
        return hello_req_payload(f["proto"])
    if t == "CALIB":
        return calib_payload(f["op"], f["arg"])
    if t == "CALIB_ACK":
        return calib_ack_payload(f["op"], f["result"], f["state"], f["token"])
    raise ValueError(f"unknown message type {t!r}")


def decode_frame(wire) -> dict:
    """Fields of one wire frame (delimiter optional). Raises ValueError with the reason. Tools, tests."""
    w = bytes(wire)
    if w.endswith(b"\0"):
        w = w[:-1]
    r = check_frame(w)
    if isinstance(r, str):
        raise ValueError(f"frame refused: {r}")
    return fields(r)


# ------------------------------------------------------------------------------- CAN
def pair_check(counts_data, meta7) -> int:
    """The META frame's last byte: the low byte of CRC-32C over COUNTS data (8) + META bytes 0-6.
    It binds the two frames of one sample. Real-time side."""
    return crc32c(bytes(counts_data) + bytes(meta7)) & 0xFF


def can_sensor(seq: int, t_us: int, pitch: int, yaw: int, flags: int) -> tuple[bytes, bytes]:
    """The two CAN frames of one sample: (COUNTS data for 0x110, META data for 0x111), sent in that
    order. Real-time side (emulator)."""
    c = COUNTS_S.pack(((pitch + 0x80000000) & 0xFFFFFFFF) - 0x80000000,
                      ((yaw + 0x80000000) & 0xFFFFFFFF) - 0x80000000)
    m7 = struct.pack("<HIB", seq & 0xFFFF, t_us & 0xFFFFFFFF, flags & 0xFF)
    return c, m7 + bytes((crc32c(c + m7) & 0xFF,))


def can_command(seq: int, mr_us: int, tr_us: int, servo_us: int, armed: bool) -> bytes:
    """CAN 0x100 data: the COMMAND payload without its type byte. Real-time side (daemon)."""
    if servo_us < 0:
        servo_us = 0
    elif servo_us > CMD_SERVO_MASK:
        servo_us = CMD_SERVO_MASK
    return struct.pack("<HHHH", seq & 0xFFFF, mr_us & 0xFFFF, tr_us & 0xFFFF,
                       servo_us | (CMD_ARMED if armed else 0))


def can_of_payload(payload) -> tuple[int, bytes]:
    """(CAN id, data) of a serial payload of a one-to-one message (not SENSOR)."""
    return CAN_ID_OF_TYPE[payload[0]], bytes(payload[1:])


def payload_of_can(can_id: int, data) -> bytes | None:
    """The serial payload of a one-to-one CAN message, or None when the id or the DLC is wrong.
    Real-time side."""
    t = TYPE_OF_CAN_ID.get(can_id)
    if t is None or len(data) != PAYLOAD_LEN[t] - 1:
        return None
    return bytes((t,)) + bytes(data)
