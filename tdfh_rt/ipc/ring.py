"""The per-tick record, the shared-memory ring that carries it out of the loop, and the command mailbox.

One tick of the loop produces one fixed-layout record (``RECORD_FORMAT``: little-endian, no padding).
The loop fills a preallocated ``TickRecord`` and hands it to ``RecordRing.push``, which copies it into
a single-producer single-consumer ring in POSIX shared memory. The consumer (the sidecar process,
``tdfh_rt.sidecar.process``) drains the ring every few milliseconds. The loop never waits for it: when the
ring is full the record is counted as dropped, and the count is in shared memory for everyone to see.

Commands go the other way through a ``Mailbox``: one command slot written by the sidecar and read by
the loop once per tick, and one acknowledgement slot written back by the loop.

Memory layout of the ring (one ``SharedMemory`` block)::

    offset   0  write count  uint64, native order   cache line 0, written by the producer only
    offset  64  read count   uint64, native order   cache line 1, written by the consumer only
    offset 128  dropped      uint64, native order   cache line 2, written by the producer only
    offset 192  magic b"TDFHREC1", record size, capacity, layout checksum (uint64 each)
    offset 256  capacity slots of RECORD_SIZE bytes; record n lives in slot n % capacity

The counters grow forever (they never wrap in practice: 2**64 ticks at 1 kHz is 584 million years).
Each is a naturally aligned 8-byte word written with one store through a ``memoryview`` cast, so a
reader never sees a torn value. The producer writes the slot first and publishes the write count
after it; the consumer copies the slots out first and publishes the read count after. On x86-64
(total store order) that is enough for the consumer to never read a half-written slot and for the
producer to never overwrite a slot being copied. Python has no memory fences, so on a weakly ordered
CPU (ARM) this relies on the many instructions the interpreter executes between the two stores.

Mailbox layout (its own ``SharedMemory`` block)::

    offset   0  command seq   uint64   bumped by the sidecar after the payload is written
    offset  64  writing seq   uint64   set by the sidecar before it writes the payload (seqlock)
    offset  72  code          uint64   ARM / DISARM / STOP / MODE / SELECT / SET_GAIN
    offset  80  mode          uint64   MODE_*; for SELECT the scenario index, for SET_GAIN the gain index
    offset  88  arg1, arg2    float64  theta, psi for the setpoint mode; the case (SELECT), the value
                                       (SET_GAIN)
    offset 104  expires       uint64   CLOCK_MONOTONIC ns after which the command is void
    offset 128  ack seq       uint64   set by the loop after result and reason
    offset 136  result        uint64   0 accepted, nonzero refused
    offset 144  reason        uint64   one of the REFUSED_* codes (REASONS gives the text)

Lifecycle (creating, attaching, closing) is not real-time. ``RecordRing.push``, ``Mailbox.poll`` and
``Mailbox.ack`` are real-time side.
"""

from __future__ import annotations

import math
import operator
import os
import secrets
import stat
import struct
import sys
import threading
import time
import zlib
from multiprocessing import resource_tracker, shared_memory

# the states, modes and refusal reasons live in tdfh_rt.states; these names stay importable from here
from tdfh_rt.states import (ACTIVE, ARMING, DISARMED, FAILSAFE, MODE_HOLD, MODE_NAMES, MODE_SCENARIO,  # noqa: F401
                            MODE_SETPOINT, REASON_NONE, REFUSAL_REASONS, REFUSED_ARMED, REFUSED_BACKEND,
                            REFUSED_BAD_GAIN, REFUSED_BAD_MODE, REFUSED_BAD_SELECTION,
                            REFUSED_BAD_SETPOINT, REFUSED_EXPIRED, REFUSED_FAILSAFE_LATCHED,
                            REFUSED_MCU_RESET, REFUSED_NOT_ACTIVE, REFUSED_NOT_DISARMED,
                            REFUSED_SHUTTING_DOWN, REFUSED_SYSTEMD_ARM, REFUSED_UNKNOWN_COMMAND,
                            STATE_NAMES, refusal_text)

# --------------------------------------------------------------------------------------------------
# the record layout
# --------------------------------------------------------------------------------------------------

#: name and struct code of every field, in wire order
RECORD_FIELDS: list[tuple[str, str]] = [
    ("seq", "Q"),           # tick index since loop start
    ("t_loop", "d"),        # s since loop start
    ("t", "d"),             # scenario time, s; 0 before the first ACTIVE tick
    ("state", "B"),         # STATE_NAMES
    ("mode", "B"),          # MODE_NAMES
    ("flags", "H"),         # FLAG_* bits
    ("theta", "d"),
    ("psi", "d"),
    ("theta_ref", "d"),
    ("theta_ref_d", "d"),
    ("theta_ref_dd", "d"),
    ("psi_ref", "d"),
    ("psi_ref_d", "d"),
    ("psi_ref_dd", "d"),
    ("e_theta", "d"),
    ("e_psi", "d"),
    ("u_theta", "d"),
    ("u_psi", "d"),
    ("u_theta_raw", "d"),
    ("u_psi_raw", "d"),
    ("pulse_mr", "H"),      # main rotor ESC pulse, us
    ("pulse_tr", "H"),      # tail rotor ESC pulse, us
    ("pulse_servo", "H"),   # phi-tilt servo pulse, us
    ("phi", "d"),
    ("x0", "d"),            # controller internal states, zero-padded
    ("x1", "d"),
    ("x2", "d"),
    ("x3", "d"),
    ("x4", "d"),
    ("x5", "d"),
    ("theta_true", "d"),    # true plant state on the simulated plant, NaN on hardware
    ("psi_true", "d"),
    ("wake_ns", "q"),       # wake lateness
    ("compute_ns", "q"),    # compute time
    ("completion_ns", "q"), # deadline to command written
    ("sample_age_ns", "q"), # sample age when the command was written
    ("sample_seq", "I"),    # sequence number of the sensor sample used
]

RECORD_FORMAT: str = "<" + "".join(code for _, code in RECORD_FIELDS)
RECORD_STRUCT = struct.Struct(RECORD_FORMAT)
RECORD_SIZE: int = RECORD_STRUCT.size
FIELD_NAMES: tuple[str, ...] = tuple(name for name, _ in RECORD_FIELDS)
#: position of each field in a decoded tuple
FIELD_INDEX: dict[str, int] = {name: i for i, name in enumerate(FIELD_NAMES)}

STATE_DISARMED, STATE_ARMING, STATE_ACTIVE, STATE_FAILSAFE = DISARMED, ARMING, ACTIVE, FAILSAFE

FLAG_STALE = 1
FLAG_INVALID = 2
FLAG_NONFINITE = 4
FLAG_OVERRUN = 8
FLAG_SAT_THETA = 16
FLAG_SAT_PSI = 32
FLAG_ESTOP = 64
FLAG_WATCHDOG = 128
FLAG_HELD = 512        # no new MCU sample this tick: the controller did not step, the command was held
FLAG_NAMES: dict[int, str] = {
    FLAG_STALE: "stale", FLAG_INVALID: "invalid", FLAG_NONFINITE: "nonfinite",
    FLAG_OVERRUN: "overrun", FLAG_SAT_THETA: "sat_theta", FLAG_SAT_PSI: "sat_psi",
    FLAG_ESTOP: "estop", FLAG_WATCHDOG: "watchdog", FLAG_HELD: "held",
}

_INT_CODES = frozenset("BHIQq")
_NAN_FIELDS = frozenset(("theta_true", "psi_true"))
#: checksum of the layout, stored in the ring header so that a mismatched build refuses to attach
LAYOUT_CRC: int = zlib.crc32((RECORD_FORMAT + "|" + ",".join(FIELD_NAMES)).encode())


def flag_names(flags: int) -> list[str]:
    """Names of the bits set in ``flags`` (unknown bits as ``bit<N>``)."""
    out = []
    for bit in range(16):
        v = 1 << bit
        if flags & v:
            out.append(FLAG_NAMES.get(v, f"bit{bit}"))
    return out


class TickRecord:
    """One tick's record, preallocated once; the loop assigns its attributes every tick.

    Integer fields (seq, state, mode, flags, pulse_*, *_ns, sample_seq) must hold ints in range of
    their struct code; the others hold floats. Unused controller states stay 0.0; theta_true and
    psi_true start as NaN (hardware has no true state).
    """

    __slots__ = FIELD_NAMES

    def __init__(self) -> None:
        for name, code in RECORD_FIELDS:
            if name in _NAN_FIELDS:
                setattr(self, name, math.nan)
            else:
                setattr(self, name, 0 if code in _INT_CODES else 0.0)

    def as_dict(self) -> dict:
        """The fields as a dict (not real-time: allocates)."""
        return {name: getattr(self, name) for name in FIELD_NAMES}


def decode(data) -> dict:
    """One record's bytes (exactly RECORD_SIZE) to a dict keyed by field name."""
    return dict(zip(FIELD_NAMES, RECORD_STRUCT.unpack(data)))


def as_dict(values: tuple) -> dict:
    """A tuple from ``RecordRing.pop_into`` (FIELD_NAMES order) to a dict."""
    return dict(zip(FIELD_NAMES, values))


# --------------------------------------------------------------------------------------------------
# shared memory plumbing (lifecycle side)
# --------------------------------------------------------------------------------------------------

_track_lock = threading.Lock()


def _attach_untracked(name: str) -> shared_memory.SharedMemory:
    """Open an existing block without registering it with this process's resource tracker.

    Python < 3.13 registers every SharedMemory it opens, and a process that merely attached would
    then unlink the block when it exits (or double-unregister in a shared tracker). Only the
    creator owns the block: it unlinks it, or its tracker does if it dies.
    """
    if sys.version_info >= (3, 13):
        return shared_memory.SharedMemory(name=name, track=False)
    with _track_lock:
        original = resource_tracker.register

        def register(rname, rtype):
            if rtype != "shared_memory":
                original(rname, rtype)

        resource_tracker.register = register
        try:
            return shared_memory.SharedMemory(name=name)
        finally:
            resource_tracker.register = original


#: every block this project creates is named PREFIX_<creator pid>_<12 hex digits>
BLOCK_PREFIXES = ("tdfh_ring", "tdfh_mbox")
_SHM_DIR = "/dev/shm"


def _new_name(prefix: str) -> str:
    return f"{prefix}_{os.getpid()}_{secrets.token_hex(6)}"


def clean_stale_blocks(shm_dir: str = _SHM_DIR) -> list[str]:
    """Remove the shared-memory blocks a killed daemon left behind (lifecycle side).

    Python's resource tracker unlinks a block when its creator dies, unless the tracker is killed
    too (SIGKILL of the whole process group). Only blocks that are ours are removed: named like
    ours (``BLOCK_PREFIXES``), regular files owned by this user, whose creator pid no longer exists.
    A block whose pid is alive (its daemon, or a recycled pid) is left alone. Returns the names
    removed.
    """
    removed = []
    try:
        names = os.listdir(shm_dir)
    except OSError:
        return removed
    uid = os.geteuid()
    import re
    pattern = re.compile(rf"^(?:{'|'.join(BLOCK_PREFIXES)})_([0-9]{{1,10}})_[0-9a-f]{{12}}$")
    for name in names:
        m = pattern.match(name)
        if m is None:
            continue
        pid_text = m.group(1)
        path = os.path.join(shm_dir, name)
        try:
            st = os.lstat(path)
        except OSError:
            continue
        if not stat.S_ISREG(st.st_mode) or st.st_uid != uid:
            continue
        try:
            os.kill(int(pid_text), 0)
            continue                    # the creator (or whoever has its pid) is alive
        except ProcessLookupError:
            pass
        except (PermissionError, OverflowError, ValueError):
            continue
        try:
            os.unlink(path)
            removed.append(name)
        except OSError:
            pass
    return removed


class RingError(Exception):
    """A shared-memory block is missing or is not what it claims to be."""


# --------------------------------------------------------------------------------------------------
# the ring
# --------------------------------------------------------------------------------------------------

_OFF_WRITE = 0
_OFF_READ = 64
_OFF_DROPPED = 128
_OFF_INFO = 192
_HEADER_SIZE = 256
_MAGIC = b"TDFHREC1"
_INFO = struct.Struct("<8sQQQ")  # magic, record size, capacity, layout checksum

#: default capacity: a power of two holding at least 4 s at 1 kHz (8192 slots = 8.2 s, 2 MiB)
DEFAULT_CAPACITY = 8192


class _SharedBlock:
    """Lifecycle of a shared-memory block owned by the process that created it (not real-time)."""

    _kind = "block"
    _owner: bool
    _shm: shared_memory.SharedMemory

    @classmethod
    def attach(cls, name: str):
        """Attach to an existing block by name (lifecycle side)."""
        try:
            shm = _attach_untracked(name)
        except FileNotFoundError:
            raise RingError(f"no {cls._kind} named '{name}'") from None
        try:
            return cls(shm, owner=False)
        except Exception:
            shm.close()
            raise

    @property
    def name(self) -> str:
        return self._shm.name

    def close(self) -> None:  # pragma: no cover - each block has its own
        raise NotImplementedError

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:
            pass

    def unlink(self) -> None:
        """Remove the block from the system (creator only, lifecycle side)."""
        if not self._owner:
            raise RingError(f"{self._kind} '{self.name}': only the process that created it unlinks it")
        try:
            self._shm.unlink()
        except FileNotFoundError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
        if self._owner:
            self.unlink()


class RecordRing(_SharedBlock):
    """Single-producer single-consumer ring of tick records in shared memory.

    The loop process creates it (``RecordRing.create``) and pushes; the sidecar attaches by name
    (``RecordRing.attach``) and pops. ``push`` never blocks: a full ring counts the record as
    dropped. ``pop_into`` returns decoded tuples in FIELD_NAMES order (``FIELD_INDEX`` maps a name
    to its position); ``pop_bytes`` returns the raw slots for consumers that store bytes.
    """

    _kind = "record ring"

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        self._shm = shm
        self._owner = owner
        buf = shm.buf
        if len(buf) < _HEADER_SIZE:
            raise RingError(f"shared memory '{shm.name}' is too small to be a record ring")
        magic, rsize, cap, crc = _INFO.unpack_from(buf, _OFF_INFO)
        if magic != _MAGIC:
            raise RingError(f"shared memory '{shm.name}' is not a record ring")
        if rsize != RECORD_SIZE or crc != LAYOUT_CRC:
            raise RingError(f"record ring '{shm.name}' has another record layout "
                            f"(size {rsize}, checksum {crc:#x}; this build: {RECORD_SIZE}, {LAYOUT_CRC:#x})")
        if cap < 1 or cap & (cap - 1) or len(buf) < _HEADER_SIZE + cap * RECORD_SIZE:
            raise RingError(f"record ring '{shm.name}' has a bad capacity {cap}")
        self.capacity = cap
        self._mask = cap - 1
        self._buf = buf
        self._w_mv = buf[_OFF_WRITE:_OFF_WRITE + 8].cast("Q")
        self._r_mv = buf[_OFF_READ:_OFF_READ + 8].cast("Q")
        self._d_mv = buf[_OFF_DROPPED:_OFF_DROPPED + 8].cast("Q")
        # producer-side and consumer-side cached copies of the counters each side owns
        self._w = self._w_mv[0]
        self._dropped = self._d_mv[0]
        self._r = self._r_mv[0]
        self._pack_into = RECORD_STRUCT.pack_into
        self._get = operator.attrgetter(*FIELD_NAMES)
        #: records refused by struct (a value out of range for its field); also counted as dropped
        self.pack_errors = 0
        self._closed = False

    # ---------------------------------------------------------------- lifecycle side

    @classmethod
    def create(cls, capacity: int = DEFAULT_CAPACITY, name: str | None = None) -> "RecordRing":
        """Create a new ring (lifecycle side). ``capacity`` must be a power of two."""
        if not isinstance(capacity, int) or capacity < 2 or capacity & (capacity - 1):
            raise ValueError(f"capacity {capacity!r} is not a power of two >= 2")
        size = _HEADER_SIZE + capacity * RECORD_SIZE
        shm = shared_memory.SharedMemory(name=name or _new_name("tdfh_ring"), create=True, size=size)
        shm.buf[:_HEADER_SIZE] = bytes(_HEADER_SIZE)
        _INFO.pack_into(shm.buf, _OFF_INFO, _MAGIC, RECORD_SIZE, capacity, LAYOUT_CRC)
        return cls(shm, owner=True)

    def close(self) -> None:
        """Unmap (lifecycle side). Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for mv in (self._w_mv, self._r_mv, self._d_mv):
            mv.release()
        self._buf = None
        self._shm.close()


    # ---------------------------------------------------------------- producer (real-time side)

    def push(self, rec: TickRecord) -> bool:
        """Copy ``rec`` into the next slot and publish it. Real-time side.

        One ``pack_into`` into shared memory and two counter stores: no I/O, no lock, no wait for the
        consumer. Returns False when the ring is full (or a field is out of range for its struct
        code); the record is then counted in ``dropped`` instead.
        """
        w = self._w
        if w - self._r_mv[0] >= self.capacity:
            self._dropped += 1
            self._d_mv[0] = self._dropped
            return False
        try:
            self._pack_into(self._buf, _HEADER_SIZE + (w & self._mask) * RECORD_SIZE, *self._get(rec))
        except struct.error:
            self.pack_errors += 1
            self._dropped += 1
            self._d_mv[0] = self._dropped
            return False
        w += 1
        self._w = w
        self._w_mv[0] = w  # publish after the slot is written
        return True

    # ---------------------------------------------------------------- consumer side

    def pending(self) -> int:
        """Records written and not yet popped (from the shared counters: valid on either side)."""
        n = self._w_mv[0] - self._r_mv[0]
        return n if n > 0 else 0

    def pop_bytes(self, max_n: int | None = None) -> bytes:
        """Copy out up to ``max_n`` records (default: all pending) as one bytes object of
        n * RECORD_SIZE bytes, oldest first, and release their slots."""
        r = self._r
        n = self._w_mv[0] - r
        if max_n is not None and n > max_n:
            n = max_n
        if n <= 0:
            return b""
        start = r & self._mask
        first = min(n, self.capacity - start)
        off = _HEADER_SIZE + start * RECORD_SIZE
        data = bytes(self._buf[off:off + first * RECORD_SIZE])
        if first < n:
            data += bytes(self._buf[_HEADER_SIZE:_HEADER_SIZE + (n - first) * RECORD_SIZE])
        r += n
        self._r = r
        self._r_mv[0] = r  # release the slots after they are copied
        return data

    def pop_into(self, max_n: int | None = None) -> list[tuple]:
        """Pop up to ``max_n`` records (default: all pending) as tuples in FIELD_NAMES order."""
        data = self.pop_bytes(max_n)
        return list(RECORD_STRUCT.iter_unpack(data)) if data else []

    @property
    def written(self) -> int:
        """Records published by the producer since creation."""
        return self._w_mv[0]

    @property
    def read(self) -> int:
        """Records popped by the consumer since creation."""
        return self._r_mv[0]

    @property
    def dropped(self) -> int:
        """Records the producer could not publish (ring full or unpackable)."""
        return self._d_mv[0]


# --------------------------------------------------------------------------------------------------
# the mailbox
# --------------------------------------------------------------------------------------------------

ARM = 1
DISARM = 2
STOP = 3
MODE = 4
SELECT = 5      # mode = scenario index, arg1 = disturbance case (only while DISARMED)
SET_GAIN = 6    # mode = gain index, arg1 = value (only while DISARMED)
COMMAND_NAMES = {ARM: "arm", DISARM: "disarm", STOP: "stop", MODE: "mode", SELECT: "select",
                 SET_GAIN: "set_gain"}

ACK_OK = 0
ACK_REFUSED = 1

#: refusal code -> text, for the operator (``tdfh_rt.states.REFUSAL_REASONS``)
REASONS = REFUSAL_REASONS
reason_text = refusal_text


_ACK_GRACE_NS = 50_000_000
# word offsets are in the module docstring; the code indexes uint64/float64 words (offset // 8)
_MB_MAGIC_OFF = 192
_MB_MAGIC = b"TDFHMBX1"
_MB_SIZE = 256


class Mailbox(_SharedBlock):
    """One command slot from the sidecar (writer) to the loop (reader), and one ack slot back.

    Loop side, once per tick::

        code = mailbox.poll()          # 0: nothing new
        if code:
            ...mailbox.mode, mailbox.arg1, mailbox.arg2...
            mailbox.ack(ACK_OK)        # or mailbox.ack(ACK_REFUSED, REFUSED_...)

    Sidecar side: ``send(code, mode, arg1, arg2, timeout) -> (ok, reason)``.
    """

    _kind = "mailbox"

    def __init__(self, shm: shared_memory.SharedMemory, owner: bool) -> None:
        buf = shm.buf
        if len(buf) < _MB_SIZE or bytes(buf[_MB_MAGIC_OFF:_MB_MAGIC_OFF + 8]) != _MB_MAGIC:
            raise RingError(f"shared memory '{shm.name}' is not a mailbox")
        self._shm = shm
        self._owner = owner
        self._u = buf[:_MB_SIZE].cast("Q")   # uint64 view, index = offset // 8
        self._f = buf[:_MB_SIZE].cast("d")   # float64 view of the same bytes
        self._seen = self._u[16]             # loop: last command seq taken (= last acked)
        self._sent = self._seen              # sidecar: last command seq sent
        self.code = 0
        self.mode = 0
        self.arg1 = 0.0
        self.arg2 = 0.0
        self._send_lock = threading.Lock()
        self._closed = False

    # ---------------------------------------------------------------- lifecycle side

    @classmethod
    def create(cls, name: str | None = None) -> "Mailbox":
        """Create a new mailbox (lifecycle side, in the loop's process)."""
        shm = shared_memory.SharedMemory(name=name or _new_name("tdfh_mbox"), create=True, size=_MB_SIZE)
        shm.buf[:_MB_SIZE] = bytes(_MB_SIZE)
        shm.buf[_MB_MAGIC_OFF:_MB_MAGIC_OFF + 8] = _MB_MAGIC
        return cls(shm, owner=True)

    def close(self) -> None:
        """Unmap (lifecycle side); waits for a ``send`` in flight in another thread to finish."""
        with self._send_lock:
            if self._closed:
                return
            self._closed = True
            self._u.release()
            self._f.release()
            self._shm.close()


    # ---------------------------------------------------------------- loop (real-time side)

    def poll(self) -> int:
        """The code of a new command, or 0. Real-time side.

        Reads one integer when there is nothing new. On a new command it copies ``mode``, ``arg1``
        and ``arg2`` into attributes and returns the code; the loop must then call ``ack``. A command
        caught while the sidecar is still writing it is left for the next tick. A command older than
        its sender's timeout (the sender has already reported "no answer") is refused here as
        expired and never reaches the loop, so a late loop cannot act on a command the operator
        was told had failed.
        """
        u = self._u            # uint64 words: [0] seq, [8] writing seq, [9] code, [10] mode, [13] expires
        s = u[0]
        if s == self._seen:
            return 0
        code = u[9]
        self.mode = u[10]
        f = self._f            # float64 words: [11] arg1, [12] arg2
        self.arg1 = f[11]
        self.arg2 = f[12]
        expires = u[13]
        if u[8] != s:  # the writer started another command meanwhile: take it next tick
            return 0
        self._seen = s
        if time.monotonic_ns() > expires:
            self.ack(ACK_REFUSED, REFUSED_EXPIRED)
            return 0
        self.code = code
        return code

    def ack(self, result: int = ACK_OK, reason: int = REASON_NONE) -> None:
        """Answer the command last returned by ``poll``. Real-time side: three integer stores.

        ``result`` 0 (ACK_OK) accepts; nonzero refuses, with ``reason`` one of the REFUSED_* codes.
        """
        u = self._u            # [16] ack seq, [17] result, [18] reason
        u[17] = result
        u[18] = reason
        u[16] = self._seen  # publish after result and reason

    # ---------------------------------------------------------------- sidecar side

    def send(self, code: int, mode: int = 0, arg1: float = 0.0, arg2: float = 0.0,
             timeout: float = 1.0) -> tuple[bool, str]:
        """Post a command and wait for the loop's ack (not real-time; thread-safe in the sender).

        Returns (True, "") when accepted, (False, reason) when refused, and
        (False, "no answer from the loop") when no ack with this command's sequence number came
        within ``timeout`` seconds (plus 50 ms for an ack already on its way). The command expires
        after ``timeout``: a loop that polls later refuses it without acting. Waits in 1 ms sleeps.
        """
        if code not in COMMAND_NAMES:
            raise ValueError(f"command code {code!r} (allowed: {sorted(COMMAND_NAMES)})")
        with self._send_lock:
            if self._closed:
                return False, REASONS[REFUSED_SHUTTING_DOWN]
            u = self._u
            f = self._f
            s = max(self._sent, u[0]) + 1
            u[8] = s           # seqlock: mark the payload as being written
            u[9] = int(code)
            u[10] = int(mode)
            f[11] = float(arg1)
            f[12] = float(arg2)
            expires = time.monotonic_ns() + int(timeout * 1e9)
            u[13] = expires
            u[0] = s           # publish after the payload
            self._sent = s
            # a loop that took the command before it expired acks it in the same tick: wait a bit
            # past the expiry so that such an ack is never reported as "no answer"
            deadline = expires + _ACK_GRACE_NS
            while True:
                if u[16] == s:
                    result = u[17]
                    reason = u[18]
                    if result == ACK_OK:
                        return True, ""
                    return False, reason_text(reason)
                if time.monotonic_ns() >= deadline:
                    return False, "no answer from the loop"
                time.sleep(0.001)
