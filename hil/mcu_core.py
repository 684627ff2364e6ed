"""The MCU's rules for an in-process emulator: the firmware's own C core (``tdfh_mcu.c`` with
``tdfh_proto.c``), built for the host as ``firmware_bridge/firmware/build/libtdfh_mcu.so`` (``make -C
firmware_bridge/firmware libmcu``, on demand) and driven through ``ctypes``. The rules exist once, in
C; this module only moves bytes and integers across.

The ctypes structures below mirror ``tdfh_mcu.h`` and ``tdfh_proto.h``. At load every field's offset
and size and every struct's size are compared with the library's own tables
(``host/tdfh_layout.c``), so a header change that this file does not follow stops the emulator with
a message instead of corrupting memory.

``McuCore`` is what the emulator (the CAN emulator, ``python -m hil serial --mcu core``) and the tests
use: ``on_payload``/``on_command``/``on_bad_frame`` for what the host sent, ``tick`` once per
emulated millisecond, ``status``, the outputs and the counters. Its per-message and per-tick methods
are the emulator's tick side: one ctypes call each on preallocated structs, no I/O.
"""

from __future__ import annotations

import ctypes
from ctypes import POINTER, Structure, Union, byref, c_char_p, c_int, c_int32, c_size_t, c_uint8, c_uint16, c_uint32

from firmware_bridge import codec
from hil.fwbuild import BUILD_DIR, CORE_SOURCES, FW_DIR, FirmwareBuildError, build_command, ensure_built

LIBRARY = BUILD_DIR / "libtdfh_mcu.so"
BUILD_COMMAND = build_command("libmcu")
IMPLEMENTATION = f"C core via ctypes ({LIBRARY.name})"


# ------------------------------------------------------------------ the C structs (tdfh_*.h)
class McuConfig(Structure):
    _fields_ = [("wd_ms", c_uint16), ("enc_stuck_ms", c_uint16), ("status_period_ms", c_uint16),
                ("servo_center_us", c_uint16), ("pitch_cpr", c_uint32), ("yaw_cpr", c_uint32),
                ("seq0", c_uint16)]


class Outputs(Structure):
    _fields_ = [("mr_us", c_uint16), ("tr_us", c_uint16), ("servo_us", c_uint16)]


class CommandMsg(Structure):
    _fields_ = [("seq", c_uint16), ("mr_us", c_uint16), ("tr_us", c_uint16), ("servo_us", c_uint16),
                ("armed", c_uint8), ("reserved", c_uint8)]


class SensorMsg(Structure):
    _fields_ = [("flags", c_uint8), ("seq", c_uint16), ("t_us", c_uint32), ("pitch", c_int32),
                ("yaw", c_int32)]


class StatusMsg(Structure):
    _fields_ = [("fw_major", c_uint8), ("fw_minor", c_uint8), ("state", c_uint8), ("wd_trips", c_uint8),
                ("rx_bad", c_uint16), ("rx_ok", c_uint16)]


class HelloMsg(Structure):
    _fields_ = [("proto", c_uint8), ("wd_ms", c_uint8), ("pitch_cpr", c_uint32), ("yaw_cpr", c_uint32)]


class CalibMsg(Structure):
    _fields_ = [("op", c_uint8), ("arg", c_uint32)]


class CalibAckMsg(Structure):
    _fields_ = [("op", c_uint8), ("result", c_uint8), ("state", c_uint8), ("token", c_uint32)]


class MsgUnion(Union):
    _fields_ = [("sensor", SensorMsg), ("command", CommandMsg), ("status", StatusMsg), ("hello", HelloMsg),
                ("hello_req_proto", c_uint8), ("calib", CalibMsg), ("calib_ack", CalibAckMsg)]


class Msg(Structure):
    _fields_ = [("type", c_uint8), ("u", MsgUnion)]


class McuState(Structure):
    _fields_ = [("cfg", McuConfig), ("now_ms", c_uint32),
                *((n, c_uint8) for n in ("armed", "link", "have_cmd", "wd_latched", "estop_latched",
                                         "estop_input", "arm_refused", "enc_fault", "boot")),
                ("last_cmd_ms", c_uint32), ("cmd", CommandMsg), ("cal_state", c_uint8),
                ("cal_token", c_uint32), ("cal_deadline_ms", c_uint32), ("cal_last_ms", c_uint32),
                ("cal_mr_us", c_uint16), ("cal_tr_us", c_uint16), ("wd_trips", c_uint8),
                ("rx_bad", c_uint16), ("rx_ok", c_uint16), ("seq", c_uint16), ("last_pitch", c_int32),
                ("last_yaw", c_int32), ("pitch_same_ms", c_uint32), ("yaw_same_ms", c_uint32),
                ("rng", c_uint32), ("out", Outputs)]


class Field(Structure):
    _fields_ = [("name", c_char_p), ("offset", c_size_t), ("size", c_size_t)]


MIRRORS = {"tdfh_mcu_t": McuState, "tdfh_msg_t": Msg, "tdfh_mcu_config_t": McuConfig}


def layout(struct, base: int = 0, prefix: str = "") -> dict[str, tuple[int, int]]:
    """The mirror's fields, flattened as C names them: {"cfg.wd_ms": (offset, size), ...}."""
    out = {}
    for name, ctype in struct._fields_:
        f = getattr(struct, name)
        if isinstance(ctype, type) and issubclass(ctype, (Structure, Union)):
            out.update(layout(ctype, base + f.offset, f"{prefix}{name}."))
        else:
            out[prefix + name] = (base + f.offset, f.size)
    return out


def check_layout(lib) -> None:
    """Every mirrored struct has the C size and every field the C offset and size; raises
    ``FirmwareBuildError`` naming the first difference."""
    for cname, mirror in MIRRORS.items():
        size = lib.tdfh_layout_sizeof(cname.encode())
        if size != ctypes.sizeof(mirror):
            raise FirmwareBuildError(f"{LIBRARY.name}: sizeof({cname}) is {size} in C and "
                                     f"{ctypes.sizeof(mirror)} in hil/mcu_core.py (the header changed: "
                                     "update the ctypes mirror)")
        fields = POINTER(Field)()
        n = lib.tdfh_layout_fields(cname.encode(), byref(fields))
        c = {fields[i].name.decode(): (fields[i].offset, fields[i].size) for i in range(n)}
        py = layout(mirror)
        if c != py:
            diff = sorted(k for k in set(c) | set(py) if c.get(k) != py.get(k))
            raise FirmwareBuildError(f"{LIBRARY.name}: {cname} differs from hil/mcu_core.py at "
                                     + ", ".join(f"{k} (C {c.get(k)}, Python {py.get(k)})" for k in diff[:4])
                                     + " (offset, size): update the ctypes mirror")


_lib = None


def load(log=None):
    """The library, built when missing or out of date, its layout checked. Lifecycle side."""
    global _lib
    if _lib is None:
        path = ensure_built("libmcu", LIBRARY, [FW_DIR / n for n in (*CORE_SOURCES, "host/tdfh_layout.c")],
                            "the MCU core library", log=log)
        try:
            # PyDLL: a call keeps the GIL. Each call is a few microseconds; CDLL would release and
            # retake the GIL around each one, and on CAN the daemon's loop thread shares this
            # process, so each retake could wait for the loop to let go of it (up to the switch
            # interval, 5 ms): the emulator fell behind the 1 kHz tick
            lib = ctypes.PyDLL(str(path))
        except OSError as e:
            raise FirmwareBuildError(f"cannot load {path}: {e} (build it again with: {BUILD_COMMAND})") from None
        lib.tdfh_layout_sizeof.argtypes = [c_char_p]
        lib.tdfh_layout_sizeof.restype = c_size_t
        lib.tdfh_layout_fields.argtypes = [c_char_p, POINTER(POINTER(Field))]
        lib.tdfh_layout_fields.restype = c_size_t
        check_layout(lib)
        sigs = {"tdfh_mcu_init": ([POINTER(McuState), POINTER(McuConfig), c_uint32], None),
                "tdfh_mcu_on_bad_frame": ([POINTER(McuState)], None),
                "tdfh_mcu_on_message": ([POINTER(McuState), POINTER(Msg), POINTER(Msg)], c_int),
                "tdfh_mcu_tick": ([POINTER(McuState), c_uint32, c_int32, c_int32, c_int, c_int, POINTER(Msg)], None),
                "tdfh_mcu_status": ([POINTER(McuState), POINTER(Msg)], c_int),
                "tdfh_unpack": ([ctypes.c_char_p, c_size_t, POINTER(Msg)], c_int),
                "tdfh_pack": ([POINTER(Msg), POINTER(c_uint8)], c_size_t)}
        for name, (args, res) in sigs.items():
            fn = getattr(lib, name)
            fn.argtypes = args
            fn.restype = res
        _lib = lib
    return _lib


class McuCore:
    """One MCU: a ``tdfh_mcu_t`` run by the C core. Times in ms of its own tick counter
    ``now_ms``. ``proto`` other than the current version rewrites the HELLO it answers, as an MCU
    of that protocol version would (the handshake-refusal tests)."""

    def __init__(self, *, wd_ms: int = 50, enc_stuck_ms: int = 0, status_period_ms: int = 100,
                 servo_center_us: int = 1500, pitch_cpr: int = 4096, yaw_cpr: int = 4096,
                 seed: int = 12345, proto: int = codec.PROTOCOL_VERSION, seq0: int = 0) -> None:
        self._lib = lib = load()
        self.proto = proto
        self.s = McuState()
        self._cfg = McuConfig(wd_ms, enc_stuck_ms, status_period_ms, servo_center_us, pitch_cpr, yaw_cpr,
                              seq0 & 0xFFFF)
        lib.tdfh_mcu_init(byref(self.s), byref(self._cfg), seed & 0xFFFFFFFF)
        # preallocated: the structs, their byref()s, their sub-structure views and the C functions,
        # so that a tick or a message costs one foreign call and a few field reads
        self._ps = byref(self.s)
        self._msg = Msg()
        self._reply = Msg()
        self._sensor = Msg()
        self._pmsg, self._preply, self._psensor = byref(self._msg), byref(self._reply), byref(self._sensor)
        self._cmd = self._msg.u.command
        self._ss = self._sensor.u.sensor
        self._out = self.s.out
        self._buf = (c_uint8 * 16)()         # TDFH_MAX_PAYLOAD
        self._hello_req = Msg(type=codec.HELLO_REQ)
        self._hello_req.u.hello_req_proto = codec.PROTOCOL_VERSION
        self._f_tick = lib.tdfh_mcu_tick
        self._f_msg = lib.tdfh_mcu_on_message
        self._f_status = lib.tdfh_mcu_status
        self._status_period = status_period_ms
        self.flags = 0             # the flags of the last SENSOR frame
        self.frame_seq = 0         # the sequence number of the last SENSOR frame

    # ------------------------------------------------------------------ messages (tick side)
    def on_bad_frame(self) -> None:
        """A frame the decoder refused. Tick side."""
        self._lib.tdfh_mcu_on_bad_frame(self._ps)

    def _payload(self, m: Msg) -> bytes:
        n = self._lib.tdfh_pack(m, self._buf)
        p = bytes(self._buf[:n])
        if m.type == codec.HELLO and self.proto != codec.PROTOCOL_VERSION:
            p = p[:1] + bytes([self.proto & 0xFF]) + p[2:]
        return p

    def on_payload(self, payload) -> bytes | None:
        """Any decoded payload from the host (type byte first); returns the reply payload, if any.
        Tick side."""
        payload = bytes(payload)
        if self._lib.tdfh_unpack(payload, len(payload), self._pmsg) != 0:
            self.on_bad_frame()
            return None
        if self._f_msg(self._ps, self._pmsg, self._preply):
            return self._payload(self._reply)
        return None

    def on_command(self, mr: int, tr: int, servo: int, armed: bool, reserved: int = 0) -> bool:
        """A decoded COMMAND. Returns True when it was valid (it fed the watchdog). Tick side."""
        self._msg.type = codec.COMMAND
        c = self._cmd
        c.mr_us, c.tr_us, c.servo_us, c.armed, c.reserved = mr, tr, servo, 1 if armed else 0, reserved
        s = self.s
        ok = s.rx_ok
        self._f_msg(self._ps, self._pmsg, self._preply)
        return s.rx_ok != ok

    def hello(self) -> bytes:
        """The HELLO payload this MCU answers a HELLO_REQ with (its boot HELLO too)."""
        self._f_msg(self._ps, byref(self._hello_req), self._preply)
        return self._payload(self._reply)

    # ------------------------------------------------------------------ the 1 ms tick (tick side)
    def tick(self, pitch: int, yaw: int, estop_open: bool = False, enc_hw_fault: bool = False,
             t_us: int = 0) -> int:
        """One tick: latches, watchdog, outputs, and the SENSOR flags (returned). Tick side."""
        self._f_tick(self._ps, t_us & 0xFFFFFFFF, pitch, yaw, 1 if estop_open else 0,
                     1 if enc_hw_fault else 0, self._psensor)
        s = self._ss
        self.frame_seq = s.seq
        f = self.flags = s.flags
        return f

    def status(self) -> bytes | None:
        """The STATUS payload when one is due after this tick, else None. Tick side."""
        p = self._status_period          # the C's rule, asked only when it can be due
        if p and self.s.now_ms % p == 0 and self._f_status(self._ps, self._preply):
            return self._payload(self._reply)
        return None

    # ------------------------------------------------------------------ state the emulator reads
    def __getattr__(self, name):
        # the C state's other fields by name (rx_ok, now_ms, last_cmd_ms, rng, ...)
        if name != "s" and "s" in self.__dict__ and name in _STATE_FIELDS:
            return getattr(self.s, name)
        raise AttributeError(name)

    @property
    def cal_state(self) -> int:
        return self.s.cal_state

    @property
    def wd_trips(self) -> int:
        return self.s.wd_trips

    @property
    def seq(self) -> int:
        return self.s.seq

    @seq.setter
    def seq(self, v: int) -> None:
        self.s.seq = v & 0xFFFF

    @property
    def armed(self) -> bool:
        return bool(self.s.armed)

    @property
    def wd_ms(self) -> int:
        return self.s.cfg.wd_ms

    @property
    def out_mr(self) -> int:
        return self._out.mr_us

    @property
    def out_tr(self) -> int:
        return self._out.tr_us

    @property
    def out_servo(self) -> int:
        return self._out.servo_us

    @property
    def outputs_zero(self) -> bool:
        return self._out.mr_us == codec.ESC_ZERO_US and self._out.tr_us == codec.ESC_ZERO_US


_STATE_FIELDS = frozenset(n for n, _ in McuState._fields_) - {"cfg", "out", "cmd", "seq", "armed", "cal_state", "wd_trips"}
